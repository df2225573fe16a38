#!/usr/bin/env python3
"""Subscribe to a dexflow `dexflow.Pose.v1` stream from Python over iceoryx2 and check it.

    python3 tools/python/subscribe_poses.py --dexflow target/debug/dexflow \
        --service dexflow/pose-pipeline/source/pose --count 50 --timeout 15

The Pose structure comes from `dexflow schema layouts` (see dexflow_iox.py). The script waits for
the service to appear, opens it without asking for more than the Rust side created, waits on the
event service of the same name (falling back to short polls), and checks every sample: header.seq
strictly increasing, a unit orientation quaternion (within 1e-6), frame_id "world" and a finite
position. It prints one JSON line and exits 0, or prints the reason on stderr and exits
1 (a check failed), 2 (bad arguments), 3 (timeout) or 4 (the service could not be opened).
Set DEXFLOW_IOX_PREFIX to the prefix of the dexflow run.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import dexflow_iox  # noqa: E402

POSE_TYPE = "dexflow.Pose.v1"
QUAT_TOLERANCE = 1e-6
EXPECTED_FRAME = "world"

EXIT_CHECK = 1
EXIT_USAGE = 2
EXIT_TIMEOUT = 3
EXIT_OPEN = 4


class Failure(Exception):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def parse_args(argv: list) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dexflow", required=True, help="path of the dexflow binary (for the layouts)")
    ap.add_argument("--service", required=True, help="iceoryx2 publish-subscribe service name")
    ap.add_argument("--count", type=int, required=True, help="samples to receive and check")
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds to wait in all (default 10)")
    args = ap.parse_args(argv)
    if args.count <= 0:
        ap.error("--count must be positive")
    if not args.timeout > 0:
        ap.error("--timeout must be positive")
    return args


def open_until(deadline: float, what: str, open_fn):
    """Calls `open_fn` until it succeeds; 'DoesNotExist'-like errors are retried until `deadline`."""
    last = None
    while True:
        try:
            return open_fn()
        except Exception as e:  # iceoryx2 raises its own exception classes
            last = e
            # The service may not be created yet (or be half created): retry those only.
            if str(e) not in ("DoesNotExist", "InsufficientPermissions", "ServiceInCorruptedState",
                              "IsMarkedForDestruction", "HangsInCreation", "InternalFailure"):
                raise Failure(EXIT_OPEN, f"cannot open the {what}: {type(e).__name__}: {e}") from e
        if time.monotonic() >= deadline:
            raise Failure(EXIT_TIMEOUT, f"timed out waiting for the {what} to appear (last error: {last})")
        time.sleep(0.05)


def check_pose(p, state: dict) -> None:
    seq = int(p.header.seq)
    if state["last_seq"] is not None and seq <= state["last_seq"]:
        raise Failure(EXIT_CHECK, f"header.seq not strictly increasing: {seq} after {state['last_seq']}")
    frame = dexflow_iox.frame_name(p.frame_id)
    if frame != EXPECTED_FRAME:
        raise Failure(EXIT_CHECK, f"sample seq {seq}: frame_id is {frame!r}, expected {EXPECTED_FRAME!r}")
    position = list(p.position)
    if not all(math.isfinite(v) for v in position):
        raise Failure(EXIT_CHECK, f"sample seq {seq}: position is not finite: {position}")
    q = list(p.orientation)
    err = abs(math.sqrt(sum(v * v for v in q)) - 1.0) if all(math.isfinite(v) for v in q) else math.inf
    if not err <= QUAT_TOLERANCE:
        raise Failure(EXIT_CHECK, f"sample seq {seq}: orientation {q} is not a unit quaternion (error {err:.3g})")
    if state["first_seq"] is None:
        state["first_seq"] = seq
        state["child_frame_id"] = dexflow_iox.frame_name(p.child_frame_id)
    state["last_seq"] = seq
    state["frame_id"] = frame
    state["max_quat_norm_error"] = max(state["max_quat_norm_error"], err)
    state["received"] += 1


def run(args: argparse.Namespace) -> dict:
    import iceoryx2 as iox2

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    try:
        types = dexflow_iox.load_types(args.dexflow)
    except dexflow_iox.LayoutError as e:
        raise Failure(EXIT_OPEN, str(e)) from e
    Pose = types.get(POSE_TYPE)
    if Pose is None:
        raise Failure(EXIT_OPEN, f"`{args.dexflow} schema layouts` has no {POSE_TYPE}")

    deadline = time.monotonic() + args.timeout
    config = dexflow_iox.iceoryx_config(iox2)
    name = iox2.ServiceName.new(args.service)
    node = (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(f"python/subscribe_poses/{os.getpid()}"))
        .config(config)
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    subscriber = listener = None
    state = {
        "received": 0,
        "first_seq": None,
        "last_seq": None,
        "frame_id": None,
        "child_frame_id": None,
        "max_quat_norm_error": 0.0,
    }
    try:
        # Plain open(): a builder setting asked for on open is a requirement the existing service
        # must meet (>= for limits, == for safe overflow), so ask for nothing but the type.
        service = open_until(
            deadline,
            f"publish-subscribe service `{args.service}`",
            lambda: node.service_builder(name).publish_subscribe(Pose).open(),
        )
        subscriber = service.subscriber_builder().create()
        try:
            events = open_until(
                min(deadline, time.monotonic() + 2.0),
                f"event service `{args.service}`",
                lambda: node.service_builder(name).event().open(),
            )
            listener = events.listener_builder().create()
        except Failure as e:
            print(f"subscribe_poses: no event service, polling instead ({e})", file=sys.stderr)

        size = ctypes.sizeof(Pose)
        pose = Pose()
        while state["received"] < args.count:
            now = time.monotonic()
            if now >= deadline:
                raise Failure(
                    EXIT_TIMEOUT,
                    f"timed out after {args.timeout:g} s with {state['received']} of {args.count} samples",
                )
            while state["received"] < args.count:
                sample = subscriber.receive()
                if sample is None:
                    break
                # Copy out and release at once: a subscriber may borrow only a few samples.
                ctypes.memmove(ctypes.addressof(pose), sample.payload_ptr, size)
                sample.delete()
                check_pose(pose, state)
            if state["received"] >= args.count:
                break
            wait = min(0.1, max(0.0, deadline - time.monotonic()))
            if listener is not None:
                listener.timed_wait(iox2.Duration.from_secs_f64(wait))
            else:
                time.sleep(min(wait, 0.005))
    finally:
        # Release the ports and the node now, so the shared memory they own goes with them.
        if listener is not None:
            listener.delete()
        if subscriber is not None:
            subscriber.delete()
        service = events = subscriber = listener = None
        del node
        dexflow_iox.remove_domain_counter_if_unused(iox2, config)
    return state


def main(argv: list) -> int:
    args = parse_args(argv)
    try:
        state = run(args)
    except Failure as e:
        print(f"subscribe_poses: error: {e}", file=sys.stderr)
        return e.code
    except ImportError as e:
        print(f"subscribe_poses: error: {e} (run tools/setup.sh)", file=sys.stderr)
        return EXIT_OPEN
    print(json.dumps(state, sort_keys=False))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
