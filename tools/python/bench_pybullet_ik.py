#!/usr/bin/env python3
"""PyBullet fingertip-IK baseline of `dexflow bench ik`: DexCap's way of solving the LEAP hand.

usage: bench_pybullet_ik.py INPUT.json [--out FILE] [--solutions]
       bench_pybullet_ik.py --self-test N [--seed S] [--urdf FILE] [--out FILE] [--solutions]

What it measures
  For every target (four fingertip positions of one hand, in the URDF's base frame) it times one
  "solve" of the hand: the four p.calculateInverseKinematics calls (one per fingertip: index, middle,
  ring, thumb) plus assembling the 16-joint solution, with time.perf_counter_ns. Not timed: setting
  the joint state before the solve, and the evaluation after it (forward kinematics of the solution
  by resetJointState + getLinkState, the tip error in mm, the joint-limit check).

How it mirrors DexCap (j96w/DexCap, STEP2_build_dataset/pybullet_ik_bimanual.py, compute_IK)
  - the same URDF (leap_hand_mesh/robot_pybullet.urdf: LEAP hand + fixed "realtip*" links at the
    physical fingertips), the same call for each fingertip:
        p.calculateInverseKinematics(body, tip_link, target, lowerLimits=lower, upperLimits=upper,
            jointRanges=upper - lower, restPoses=rest, maxNumIterations=1000, residualThreshold=0.001)
    with the limits in PyBullet's movable-joint order (DexCap read them from getJointInfo) and the
    rest pose (DexCap's HAND_Q, given there in PyBullet's order; here it arrives in motor order and
    is permuted by joint name);
  - from each call's 16-value result only the 4 joints of that finger are kept. DexCap sliced
    [4i:4i+4] with end-effector link indices [4, 9, 14, 19]; this script maps by joint name instead
    and asserts that, for DexCap's URDF, the two pick the same entries (see Hand.__init__);
  - differences: p.DIRECT instead of the GUI, gravity 0, no plane / marker balls / second hand, a
    fixed base at the origin with identity orientation (DexCap moved a free base with
    resetBasePositionAndOrientation; the IK works in the base frame either way), and the joint state
    is set with resetJointState instead of following position-control motors through stepSimulation.

Modes of a target set
  independent  before each target every joint is reset to `rest`;
  stream       before each target the joints are reset to the previous target's solution (the first
               target starts from `rest`): what DexCap's loop effectively did, its simulated body
               following the last solution (DexCap's body lagged behind it, gain 0.3, and was kept
               within the limits by the simulation; here it is reset exactly to the solution, even
               one that violates a limit).

Input (JSON): {"urdf": path, "joint_names": [16 names, the order of every joint vector below (motor
  order)], "tip_links": [names: index, middle, ring, thumb], "finger_joints": [[names] per tip],
  "rest": [...], "lower": [...], "upper": [...], "sets": [{"name": str, "mode": "independent" |
  "stream", "targets": [[[x, y, z] per tip] per target]}]}. Unknown fields are errors.

Output (JSON, on stdout or to --out): {"pybullet_version", "urdf", "urdf_stripped" (true when the
  meshes were missing and a copy without <visual>/<collision> was loaded), "ik_joint_order" (the
  movable joints in PyBullet's order), ["self_test": {"n", "seed"}], "sets": [{"name", "mode", "n",
  "solve_ms": {p50, p90, p99, max, mean} (per hand), "error_mm": {median, p95, max, mean} (over all
  tips of all targets), "error_mm_by_tip": {tip: {median, p95, max, mean}}, "limit_violations":
  {"joints" (joint values outside [lower - 1e-9, upper + 1e-9], over all solves), "solves" (solves
  with at least one), "max_rad" (largest distance outside a limit, 0 if none)}, ["solutions": [[16
  floats, motor order] per target] with --solutions]}]}. Percentiles are nearest-rank over the full
  sample.

--self-test N generates its own input (nothing is written): the DexCap URDF (or --urdf), joints "0".."15",
  DexCap's HAND_Q as the rest pose, the URDF's limits; set "independent" = FK tip positions of N
  joint vectors drawn uniformly within the limits; set "stream" = FK tip positions along a smooth
  random walk of N steps from the rest pose (per-step velocity an AR(1) process, std ~0.03 rad,
  reflected at the limits). Seeded (--seed, default 0).

Errors (bad JSON, a wrong or missing field, a URDF that does not load, an unknown tip link or joint
name) go to stderr as one line and exit 1. PyBullet itself prints "pybullet build time: ..." (and
URDF warnings) on stderr; stdout carries only the JSON.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import sys
import tempfile
import time
import xml.etree.ElementTree as ET

import numpy as np
import pybullet as p

PROG = "bench_pybullet_ik.py"
LIMIT_TOL = 1e-9  # rad: a joint value outside [lower - tol, upper + tol] is a violation
IK_OPTIONS = {"maxNumIterations": 1000, "residualThreshold": 0.001}  # DexCap's
DEXCAP_TIP_LINK_INDICES = [4, 9, 14, 19]  # DexCap's leapEndEffectorIndex
DEXCAP_URDF = os.path.normpath(
    os.path.join(
        os.path.dirname(os.path.abspath(__file__)),
        "../../../shared/robots/leap_hand/leap_hand_right_DexCap_pybullet.urdf",
    )
)
TOP_FIELDS = ("urdf", "joint_names", "tip_links", "finger_joints", "rest", "lower", "upper", "sets")
SET_FIELDS = ("name", "mode", "targets")
MODES = ("independent", "stream")


class InputError(Exception):
    """A problem with the input or the URDF; reported as one line on stderr, exit code 1."""


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message: str):  # a usage error exits 1 too, not argparse's 2
        self.print_usage(sys.stderr)
        self.exit(1, f"{PROG}: error: {message}\n")


# ---------------------------------------------------------------------------------------------
# Input


def _names(value, what: str) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(x, str) for x in value):
        raise InputError(f"'{what}' must be a non-empty list of strings")
    if len(set(value)) != len(value):
        raise InputError(f"'{what}' has a repeated name")
    return value


def _floats(value, n: int, what: str) -> list[float]:
    ok = isinstance(value, list) and len(value) == n
    ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
    if not ok or not all(math.isfinite(x) for x in value):
        raise InputError(f"'{what}' must be a list of {n} finite numbers")
    return [float(x) for x in value]


def _fields(obj, allowed: tuple[str, ...], what: str) -> None:
    if not isinstance(obj, dict):
        raise InputError(f"{what} must be a JSON object")
    unknown = [k for k in obj if k not in allowed]
    if unknown:
        raise InputError(f"{what}: unknown field '{unknown[0]}' (expected {', '.join(allowed)})")
    missing = [k for k in allowed if k not in obj]
    if missing:
        raise InputError(f"{what}: missing field '{missing[0]}'")


def parse_spec(doc) -> dict:
    """Validates the input document; returns it with numbers as floats."""
    _fields(doc, TOP_FIELDS, "input")
    if not isinstance(doc["urdf"], str) or not doc["urdf"]:
        raise InputError("'urdf' must be a path")
    joint_names = _names(doc["joint_names"], "joint_names")
    tip_links = _names(doc["tip_links"], "tip_links")
    fj = doc["finger_joints"]
    if not isinstance(fj, list) or len(fj) != len(tip_links):
        raise InputError(f"'finger_joints' must be a list of {len(tip_links)} lists (one per tip link)")
    finger_joints = [_names(f, f"finger_joints[{i}]") for i, f in enumerate(fj)]
    for i, f in enumerate(finger_joints):
        for name in f:
            if name not in joint_names:
                raise InputError(f"finger_joints[{i}]: joint '{name}' is not in 'joint_names'")
    n = len(joint_names)
    spec = {
        "urdf": doc["urdf"],
        "joint_names": joint_names,
        "tip_links": tip_links,
        "finger_joints": finger_joints,
        "rest": _floats(doc["rest"], n, "rest"),
        "lower": _floats(doc["lower"], n, "lower"),
        "upper": _floats(doc["upper"], n, "upper"),
        "sets": [],
    }
    for i, (lo, hi) in enumerate(zip(spec["lower"], spec["upper"])):
        if lo > hi:
            raise InputError(f"joint '{joint_names[i]}': lower {lo} > upper {hi}")
    if not isinstance(doc["sets"], list) or not doc["sets"]:
        raise InputError("'sets' must be a non-empty list")
    for s_i, s in enumerate(doc["sets"]):
        what = f"sets[{s_i}]"
        _fields(s, SET_FIELDS, what)
        if not isinstance(s["name"], str):
            raise InputError(f"{what}.name must be a string")
        if s["mode"] not in MODES:
            raise InputError(f"{what}.mode must be one of {', '.join(MODES)} (got {s['mode']!r})")
        if not isinstance(s["targets"], list) or not s["targets"]:
            raise InputError(f"{what}.targets must be a non-empty list")
        targets = []
        for t_i, t in enumerate(s["targets"]):
            if not isinstance(t, list) or len(t) != len(tip_links):
                raise InputError(f"{what}.targets[{t_i}] must be a list of {len(tip_links)} [x, y, z]")
            targets.append([_floats(xyz, 3, f"{what}.targets[{t_i}][{k}]") for k, xyz in enumerate(t)])
        spec["sets"].append({"name": s["name"], "mode": s["mode"], "targets": targets})
    return spec


def read_spec(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except OSError as e:
        raise InputError(f"cannot read {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: bad JSON: {e}") from None
    return parse_spec(doc)


# ---------------------------------------------------------------------------------------------
# The hand in PyBullet


def _missing_meshes(urdf: str) -> tuple[ET.ElementTree, list[str]]:
    try:
        tree = ET.parse(urdf)
    except OSError as e:
        raise InputError(f"URDF {urdf}: cannot read: {e.strerror}") from None
    except ET.ParseError as e:
        raise InputError(f"URDF {urdf}: bad XML: {e}") from None
    base = os.path.dirname(os.path.abspath(urdf))
    missing = []
    for mesh in tree.getroot().iter("mesh"):
        name = mesh.get("filename", "")
        path = name[len("file://"):] if name.startswith("file://") else name
        if name.startswith("package://") or not os.path.isfile(os.path.join(base, path)):
            missing.append(name)
    return tree, missing


class Hand:
    """One hand loaded in its own p.DIRECT client, fixed base at the origin, identity orientation."""

    def __init__(self, spec: dict):
        self.joint_names = spec["joint_names"]
        self.cid = p.connect(p.DIRECT)
        p.setGravity(0, 0, 0, physicsClientId=self.cid)
        self.body, self.urdf_stripped = self._load(spec["urdf"])

        # PyBullet's joints: index == child link index; the link name is getJointInfo()[12].
        infos = [p.getJointInfo(self.body, j, physicsClientId=self.cid)
                 for j in range(p.getNumJoints(self.body, physicsClientId=self.cid))]
        joint_index = {info[1].decode(): info[0] for info in infos}
        link_index = {info[12].decode(): info[0] for info in infos}
        parent = {info[0]: info[16] for info in infos}
        # calculateInverseKinematics takes and returns one value per movable joint, in joint-index
        # (= qIndex) order. For DexCap's URDF that is, per finger, "1","0","2","3" (MCP flex before
        # abduction, the chain order), then "12".."15" for the thumb: verified, not assumed.
        movable = [info for info in infos if info[2] != p.JOINT_FIXED]
        if any(info[2] not in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC) for info in movable):
            raise InputError("URDF has a joint that is neither fixed, revolute nor prismatic")
        if [info[3] for info in movable] != sorted(info[3] for info in movable):
            raise InputError("PyBullet's qIndex order differs from its joint order")
        self.ik_names = [info[1].decode() for info in movable]
        ik_pos = {name: k for k, name in enumerate(self.ik_names)}
        self.movable_indices = [info[0] for info in movable]

        if set(self.joint_names) != set(self.ik_names):
            extra = [n for n in self.joint_names if n not in ik_pos]
            if extra:
                kind = "a fixed joint" if extra[0] in joint_index else "not found in the URDF"
                raise InputError(f"joint_names: joint '{extra[0]}' is {kind}")
            absent = [n for n in self.ik_names if n not in self.joint_names]
            raise InputError(f"joint_names: movable joint '{absent[0]}' of the URDF is missing "
                             "(calculateInverseKinematics needs every movable joint)")
        motor_pos = {name: m for m, name in enumerate(self.joint_names)}
        self.motor_of_ik = [motor_pos[name] for name in self.ik_names]  # ik k -> motor m

        def to_ik(motor_vec: list[float]) -> list[float]:
            return [motor_vec[m] for m in self.motor_of_ik]

        self.rest = list(spec["rest"])
        self.lower = list(spec["lower"])
        self.upper = list(spec["upper"])
        self.ik_kwargs = {
            "lowerLimits": to_ik(self.lower),
            "upperLimits": to_ik(self.upper),
            "jointRanges": [hi - lo for lo, hi in zip(to_ik(self.lower), to_ik(self.upper))],
            "restPoses": to_ik(self.rest),
            **IK_OPTIONS,
            "physicsClientId": self.cid,
        }

        # Per finger: its tip link and the (returned-vector index, motor index) pairs it keeps.
        self.tip_names = spec["tip_links"]
        self.tips = []
        self.fingers = []
        for i, (tip, names) in enumerate(zip(spec["tip_links"], spec["finger_joints"])):
            if tip not in link_index:
                raise InputError(f"tip link '{tip}' not found in the URDF")
            link = link_index[tip]
            chain, j = [], link  # the movable joints between the base and the tip
            while j != -1:
                if j in self.movable_indices:
                    chain.append(infos[j][1].decode())
                j = parent[j]
            if set(chain) != set(names):
                raise InputError(f"finger_joints[{i}] = {names} but the movable joints from the base "
                                 f"to tip link '{tip}' are {sorted(chain, key=ik_pos.get)}")
            self.tips.append(link)
            self.fingers.append((link, [(ik_pos[n], motor_pos[n]) for n in names]))

        # DexCap kept result[4i:4i+4] of the call for end-effector index [4, 9, 14, 19][i]. For its
        # URDF (tips realtip..realtip_4 at those link indices, 4 joints a finger) the name mapping
        # above keeps exactly those entries: assert it, so that the baseline is DexCap's.
        self.dexcap_layout = self.tips == DEXCAP_TIP_LINK_INDICES
        if self.dexcap_layout:
            for i, (_, pairs) in enumerate(self.fingers):
                kept = sorted(k for k, _ in pairs)
                assert kept == list(range(4 * i, 4 * i + 4)), (
                    f"finger {i}: joint-name mapping keeps {kept}, DexCap's slicing "
                    f"[{4 * i}:{4 * i + 4}]")

        # One untimed call, so that no first-call cost lands in the first measured solve.
        self.set_q(self.rest)
        self.solve([self.tip_positions()[0]] * len(self.tips))

    def _load(self, urdf: str) -> tuple[int, bool]:
        if not os.path.isfile(urdf):
            raise InputError(f"URDF {urdf} not found")
        tree, missing = _missing_meshes(urdf)
        stripped = bool(missing)
        with tempfile.TemporaryDirectory(prefix="bench_pybullet_ik.") as tmp:
            path = urdf
            if stripped:
                # The meshes are not there (the shared URDFs come without their STLs) and PyBullet
                # 3.2.7 refuses such a URDF ("failed to parse link"). The IK needs only the joints
                # and links, so load a copy without any <visual>/<collision> element.
                for link in tree.getroot().iter("link"):
                    for tag in ("visual", "collision"):
                        for e in link.findall(tag):
                            link.remove(e)
                path = os.path.join(tmp, os.path.basename(urdf))
                tree.write(path)
            try:
                body = p.loadURDF(path, [0, 0, 0], [0, 0, 0, 1], useFixedBase=True,
                                  physicsClientId=self.cid)
            except p.error as e:
                raise InputError(f"URDF {urdf} failed to load in PyBullet: {e}") from None
        return body, stripped

    def set_q(self, q_motor: list[float]) -> None:
        for j, m in zip(self.movable_indices, self.motor_of_ik):
            p.resetJointState(self.body, j, q_motor[m], physicsClientId=self.cid)

    def solve(self, targets: list[list[float]]) -> list[float]:
        """DexCap's solve: one IK call per tip from the current state; returns 16 values, motor order."""
        q = [0.0] * len(self.joint_names)
        for (link, pairs), target in zip(self.fingers, targets):
            result = p.calculateInverseKinematics(self.body, link, target, **self.ik_kwargs)
            for k, m in pairs:
                q[m] = result[k]
        return q

    def tip_positions(self) -> list[tuple[float, float, float]]:
        # [4] = worldLinkFramePosition: the URDF link frame, which is what the targets are
        # ([0] is the centre of mass; the same point for the realtip links, whose inertial origin
        # is 0, but not in general). PyBullet returns [4] rounded to float32 (~1e-8 m here).
        return [p.getLinkState(self.body, link, computeForwardKinematics=True,
                               physicsClientId=self.cid)[4] for link in self.tips]

    def close(self) -> None:
        p.disconnect(physicsClientId=self.cid)


# ---------------------------------------------------------------------------------------------
# Benchmark


def _rank(sorted_x: list[float], pct: int) -> float:
    """Nearest-rank percentile of a sorted sample; pct an integer in 1..100."""
    n = len(sorted_x)
    return sorted_x[max(1, (pct * n + 99) // 100) - 1]


def _summary(x: list[float], pcts: tuple[tuple[str, int], ...]) -> dict:
    s = sorted(x)
    out = {key: _rank(s, pct) for key, pct in pcts}
    out["max"] = s[-1]
    out["mean"] = math.fsum(s) / len(s)
    return out


TIME_PCTS = (("p50", 50), ("p90", 90), ("p99", 99))
ERROR_PCTS = (("median", 50), ("p95", 95))


def run_set(hand: Hand, s: dict, keep_solutions: bool) -> dict:
    ns, errors, solutions = [], [], []
    errors_by_tip = [[] for _ in hand.tips]
    bad_joints = bad_solves = 0
    max_violation = 0.0
    previous = hand.rest
    for targets in s["targets"]:
        hand.set_q(hand.rest if s["mode"] == "independent" else previous)
        t0 = time.perf_counter_ns()
        q = hand.solve(targets)
        t1 = time.perf_counter_ns()
        ns.append(t1 - t0)

        hand.set_q(q)
        for k, (got, want) in enumerate(zip(hand.tip_positions(), targets)):
            e = 1000.0 * math.dist(got, want)
            errors.append(e)
            errors_by_tip[k].append(e)
        violations = [max(lo - v, v - hi) for v, lo, hi in zip(q, hand.lower, hand.upper)]
        n_bad = sum(1 for d in violations if d > LIMIT_TOL)
        bad_joints += n_bad
        bad_solves += n_bad > 0
        max_violation = max(max_violation, *violations)
        if keep_solutions:
            solutions.append(q)
        previous = q
    out = {
        "name": s["name"],
        "mode": s["mode"],
        "n": len(s["targets"]),
        "solve_ms": _summary([t / 1e6 for t in ns], TIME_PCTS),
        "error_mm": _summary(errors, ERROR_PCTS),
        "error_mm_by_tip": {tip: _summary(e, ERROR_PCTS) for tip, e in zip(hand.tip_names, errors_by_tip)},
        "limit_violations": {"joints": bad_joints, "solves": bad_solves, "max_rad": max(0.0, max_violation)},
    }
    if keep_solutions:
        out["solutions"] = solutions
    return out


# ---------------------------------------------------------------------------------------------
# Self-test input


def self_test_spec(n: int, seed: int, urdf: str) -> tuple[dict, Hand]:
    """Builds the input for --self-test: targets by PyBullet FK of sampled joint vectors."""
    names = [str(i) for i in range(16)]
    probe = {
        "urdf": urdf, "joint_names": names,
        "tip_links": ["realtip", "realtip_2", "realtip_3", "realtip_4"],
        "finger_joints": [names[4 * i:4 * i + 4] for i in range(4)],
        "rest": [0.0] * 16, "lower": [-1.0] * 16, "upper": [1.0] * 16, "sets": [],
    }
    hand = Hand(probe)  # only to read the URDF's limits and joint order
    info = {p.getJointInfo(hand.body, j, physicsClientId=hand.cid)[1].decode():
            p.getJointInfo(hand.body, j, physicsClientId=hand.cid)
            for j in hand.movable_indices}
    lower = np.array([info[m][8] for m in names])
    upper = np.array([info[m][9] for m in names])
    # DexCap's HAND_Q, in PyBullet's movable-joint order; mapped to motor order by name.
    pi = math.pi
    hand_q = [pi / 6, -pi / 6, pi / 3, pi / 3, pi / 6, 0.0, pi / 3, pi / 3,
              pi / 6, pi / 6, pi / 3, pi / 3, pi / 6, pi / 6, pi / 3, pi / 3]
    rest = [0.0] * 16
    for k, name in enumerate(hand.ik_names):
        rest[names.index(name)] = hand_q[k]
    hand.close()

    rng = np.random.default_rng(seed)
    independent = rng.uniform(lower, upper, size=(n, 16))
    walk = np.empty((n, 16))
    q, v = np.array(rest), np.zeros(16)
    for k in range(n):
        v = 0.9 * v + 0.013 * rng.standard_normal(16)  # stationary std of v ~ 0.03 rad/step
        q = q + v
        over, under = q > upper, q < lower  # reflect at the limits
        q[over], v[over] = 2 * upper[over] - q[over], -v[over]
        q[under], v[under] = 2 * lower[under] - q[under], -v[under]
        q = np.clip(q, lower, upper)
        walk[k] = q

    spec = dict(probe, rest=rest, lower=lower.tolist(), upper=upper.tolist())
    hand = Hand(spec)
    sets = []
    for name, qs in (("independent", independent), ("stream", walk)):
        targets = []
        for qk in qs:
            hand.set_q(qk.tolist())
            targets.append([list(t) for t in hand.tip_positions()])
        sets.append({"name": name, "mode": name, "targets": targets})
    spec["sets"] = sets
    return spec, hand


# ---------------------------------------------------------------------------------------------


def main(argv: list[str]) -> int:
    ap = ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    ap.add_argument("input", nargs="?", help="the input JSON file")
    ap.add_argument("--out", help="write the JSON result here instead of stdout")
    ap.add_argument("--solutions", action="store_true", help="include every solution in the output")
    ap.add_argument("--self-test", type=int, metavar="N", help="generate N targets per mode and run them")
    ap.add_argument("--seed", type=int, default=0, help="seed of --self-test (default 0)")
    ap.add_argument("--urdf", default=DEXCAP_URDF, help="URDF of --self-test (default: DexCap's)")
    args = ap.parse_args(argv)
    if (args.input is None) == (args.self_test is None):
        ap.error("give either INPUT.json or --self-test N")
    if args.self_test is not None and args.self_test < 1:
        ap.error("--self-test N needs N >= 1")

    try:
        if args.self_test is not None:
            spec, hand = self_test_spec(args.self_test, args.seed, args.urdf)
        else:
            spec = read_spec(args.input)
            hand = Hand(spec)
        result = {
            "pybullet_version": importlib.metadata.version("pybullet"),
            "urdf": os.path.abspath(spec["urdf"]),
            "urdf_stripped": hand.urdf_stripped,
            "ik_joint_order": hand.ik_names,
        }
        if args.self_test is not None:
            result["self_test"] = {"n": args.self_test, "seed": args.seed}
        result["sets"] = [run_set(hand, s, args.solutions) for s in spec["sets"]]
        hand.close()
    except InputError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1

    text = json.dumps(result, indent=1) + "\n"
    if args.out:
        try:
            with open(args.out, "w", encoding="utf-8") as f:
                f.write(text)
        except OSError as e:
            print(f"{PROG}: error: cannot write {args.out}: {e.strerror}", file=sys.stderr)
            return 1
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
