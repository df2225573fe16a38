#!/usr/bin/env python3
"""Independent check of an MCAP file with Rerun: does Rerun read it, and what does it make of it?

usage: check_rerun.py FILE.mcap [--expect KIND=SUBSTRING ...] [--keep-rrd OUT.rrd] [--allow-check-problems]

KIND is one of
  pose    a transform or pose (Transform3D, or InstancePoses3D with data) on the entity; note that
          a PointCloud's own pose counts too
  image   a colour image (Image with an RGB/RGBA/BGR/BGRA colour model or a YUV/Bayer pixel format,
          or EncodedImage / VideoStream)
  depth   a depth image: DepthImage, or a single-channel Image of U16 or float pixels
  points  3-D points (Points3D with at least one position)
  pinhole a camera model (Pinhole:image_from_camera)
and SUBSTRING must occur in the entity path or in the MCAP topic it came from. Each --expect must
be met by at least one entity.

Steps (all with the Rerun CLI of the installed rerun-sdk, headless, analytics off through CI=1):
  1. `rerun mcap check --full FILE`: fails on a non-zero exit, on a topic whose status is not `ok`
     (e.g. "unordered chunks on message_log_time", "whole-topic row-order conflict"; pass
     --allow-check-problems to report those without failing) and on ERROR lines (decode failures).
  2. `rerun mcap convert FILE -o TMP.rrd --application-id dexflow-check`: fails on a non-zero exit
     and on any ERROR line. This matters: convert exits 0 even when it could not load the file or
     dropped messages ("Failed to decode message on channel ...", "Lens error ...").
  3. `rerun rrd verify TMP.rrd`: Rerun's own check that every column deserializes.
  4. Reads TMP.rrd back with `rerun.chunk.RrdReader` and, per entity, counts the rows that carry
     each archetype's components. Fails when a channel that has messages produced no rows, when a
     1:1 channel produced fewer rows than it has messages (a message was dropped), when a known
     Foxglove schema did not produce its archetype, when an image buffer does not match its format,
     and on an all-zero quaternion (the Viewer treats it as an invalid transform and hides the
     entity).
Prints a short report, then `OK: ...` and exits 0, or the problems and exits 1.

What Rerun 0.41's MCAP importer makes of dexflow's channels (found by experiment, see
make_foxglove_mcap.py beside this file):
  Entity path = the channel topic, parsed as an entity path: `/dexcap-capture/rig/chest` stays
  `/dexcap-capture/rig/chest`; a missing leading `/` is added, empty parts are dropped (`//a//b/` ->
  `/a/b`), and a space or `:` is escaped with a backslash (`/a b:c` -> `/a\\ b\\:c`). Every entity
  also gets a static row with McapChannel:* / McapSchema:* (topic, encoding, schema name and bytes);
  `/__mcap_properties` holds RecordingInfo and McapStatistics. Timelines: message_log_time,
  message_publish_time, plus `timestamp` (the message's own timestamp field) for Foxglove schemas.
    foxglove.PoseInFrame       InstancePoses3D:{translations,quaternions} + CoordinateFrame:frame =
                               frame_id; one row per message. No Transform3D: the pose is an instance
                               pose of the entity, placed in frame frame_id.
    foxglove.PosesInFrame      the same, one instance per pose.
    foxglove.FrameTransforms   Transform3D:{translation,quaternion,parent_frame,child_frame} on the
                               topic's entity, one row per transform (so rows >= messages); the
                               frames are named by parent/child_frame_id, not by entity paths.
    foxglove.RawImage          Image:{buffer,format} + CoordinateFrame:frame = "<frame_id>_image_plane";
                               rgb8 -> colour model RGB, U8 (bgr8 BGR, rgba8 RGBA, mono8 L).
                               16UC1 -> Image, no colour model, U16: NOT a DepthImage (32FC1 the same
                               with F32; mono16 -> L U16). No encoding gives DepthImage (no meter).
                               `step` padding is removed. A buffer shorter than the format needs is
                               imported silently (caught here). An encoding Rerun does not know
                               (e.g. "weird99") drops the Image components of the whole chunk.
    foxglove.CameraCalibration Pinhole:{image_from_camera,resolution,parent_frame=frame_id,
                               child_frame="<frame_id>_image_plane"}: so a RawImage is shown through
                               the calibration whose frame_id equals the image's frame_id.
    foxglove.PointCloud        Points3D:{positions,colors} + InstancePoses3D (the cloud's pose) +
                               CoordinateFrame:frame. FLOAT32 red/green/blue in [0,1] become the
                               right colours (x255); FLOAT32 values above 1 clamp to white; UINT8
                               colour fields are taken as they are. A cloud without pose, or a pose
                               without position or orientation, gives null InstancePoses3D columns
                               that `rerun rrd verify` rejects: write pose.position and
                               pose.orientation always. An empty orientation gives quaternion (0,0,0,0).
    foxglove.JointStates       no semantic decoder: the generic protobuf decoder gives one column
                               `foxglove.JointStates:message` (archetype "foxglove.JointStates"), a
                               struct {timestamp, joints: [{name, position, velocity, acceleration,
                               effort}]}; nothing is drawn (no Scalars, no transforms).
    dexflow.* (protobuf)       the same generic `<schema name>:message` struct column.
    JSON (no schema)           the raw decoder: McapMessage:data (the bytes), with a WARN "does not
                               specify a schema".
  Unknown protobuf fields (numbers >= 1000 appended by dexflow) are skipped by every decoder above.
  A Foxglove-named schema with empty schema data makes the whole import fail ("does not define a
  schema"). `rerun mcap check --full` does not fail on decode errors (it logs ERROR lines) and exits 0
  even when a topic is marked PROBLEM.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

KINDS = ("pose", "image", "depth", "points", "pinhole")
ANSI = re.compile(r"\x1b\[[0-9;]*m")
LOG_LINE = re.compile(r"^\S+Z\s+(ERROR|WARN|INFO|DEBUG|TRACE)\s+(\S+?):\s(.*)$")
# The Foxglove schemas whose semantic decoders were verified: the components each must give.
SCHEMA_NEEDS = {
    "foxglove.PoseInFrame": ("InstancePoses3D:translations", "InstancePoses3D:quaternions"),
    "foxglove.PosesInFrame": ("InstancePoses3D:translations", "InstancePoses3D:quaternions"),
    "foxglove.FrameTransforms": ("Transform3D:parent_frame", "Transform3D:child_frame"),
    "foxglove.FrameTransform": ("Transform3D:parent_frame", "Transform3D:child_frame"),
    "foxglove.RawImage": ("Image:buffer", "Image:format"),
    "foxglove.CameraCalibration": ("Pinhole:image_from_camera",),
    "foxglove.PointCloud": ("Points3D:positions",),
}
# Schemas whose messages may give any number of rows (so rows < messages is no loss).
MANY_ROWS = {"foxglove.FrameTransforms"}
COLOUR_MODELS = {"RGB", "RGBA", "BGR", "BGRA"}
CHANNELS = {"L": 1, "RGB": 3, "RGBA": 4, "BGR": 3, "BGRA": 4, None: 1}
DEPTH_TYPES = {"U16", "F16", "F32", "F64"}


class Fail(Exception):
    pass


def rerun_cli() -> list[str]:
    """The CLI binary that ships with the imported rerun-sdk (so CLI and reader agree), else PATH."""
    try:
        import rerun_cli  # noqa: PLC0415 - part of rerun-sdk

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return [str(exe)]
    except ImportError:
        pass
    exe = shutil.which("rerun")
    if exe:
        return [exe]
    raise Fail("the rerun CLI was not found: install rerun-sdk (bash tools/setup.sh)")


def run(cli: list[str], *args: str) -> tuple[int, str, list[tuple[str, str]]]:
    """Runs the CLI; returns (exit code, stdout, [(level, message)] of its log lines on stderr)."""
    env = dict(os.environ, CI="1", NO_COLOR="1")  # CI: Rerun's analytics stay off; nothing is sent
    env.setdefault("RUST_LOG", "warn")
    p = subprocess.run([*cli, *args], capture_output=True, text=True, env=env, timeout=3600)
    logs: list[list[str]] = []
    for line in ANSI.sub("", p.stderr).splitlines():
        m = LOG_LINE.match(line.strip())
        if m:
            logs.append([m.group(1), m.group(3)])
        elif line.startswith("Error"):
            logs.append(["ERROR", line.strip()])
        elif logs and (line[:1].isspace() or line.strip() in ("}", "]", ")")) and line.strip():
            # a log message that goes on over several lines (indented, or the closing bracket)
            logs[-1][1] += " " + line.strip()
        elif line.strip():
            logs.append(["OTHER", line.strip()])
    return p.returncode, ANSI.sub("", p.stdout), [(lvl, msg) for lvl, msg in logs]


def short(msg: str, limit: int = 400) -> str:
    return msg if len(msg) <= limit else msg[: limit - 3] + "..."


VERIFY_LINE = re.compile(r'^"[^"]*": (.*?)(?: Column metadata: \{.*\})?$')


def verify_problem(msg: str) -> str:
    m = VERIFY_LINE.match(msg)
    msg = m.group(1) if m else msg
    if "InstancePoses3D" in msg and "non-nullable" in msg:
        msg += (" (an absent pose, pose.position or pose.orientation submessage becomes a null:"
                " write them always, zero or not)")
    return msg


def parse_check_table(out: str) -> list[tuple[str, str, str]]:
    """(status, topic, issues) rows of `rerun mcap check`'s table."""
    rows, in_table = [], False
    for line in out.splitlines():
        if line.startswith("Status"):
            in_table = True
            continue
        if not in_table or not line.strip() or set(line.strip()) <= {"─", "-"}:
            continue
        parts = re.split(r"\s{2,}", line.strip())
        if len(parts) >= 4:
            rows.append((parts[0], parts[-2] if len(parts) >= 5 else parts[3], parts[-1]))
    return rows


class Entity:
    def __init__(self, path: str):
        self.path = path
        self.topic = self.schema = self.encoding = None
        self.rows = 0  # temporal rows, over all chunks
        self.nonnull: dict[str, int] = defaultdict(int)  # component -> rows where it has a value
        self.archetypes: dict[str, set[str]] = defaultdict(set)
        self.timelines: set[str] = set()
        self.formats: dict[str, int] = defaultdict(int)  # "Image RGB U8 64x36" -> rows
        self.points = 0
        self.coloured_points = 0
        self.colours: set[int] = set()  # RGBA as 0xRRGGBBAA
        self.frames: set[str] = set()
        self.transforms: set[str] = set()
        self.problems: list[str] = []

    def has(self, component: str) -> bool:
        return self.nonnull.get(component, 0) > 0

    def kinds(self) -> list[str]:
        k = []
        pose_arch = {"Transform3D", "InstancePoses3D"}
        if any(self.has(c) for a in pose_arch for c in self.archetypes.get(a, ())
               if not c.endswith("_frame")):
            k.append("pose")
        colour = any(f.split()[1] in COLOUR_MODELS or f.split()[1].startswith("pixel_format=")
                     for f in self.formats if f.startswith("Image "))
        if colour or any(self.has(c) for a in ("EncodedImage", "VideoStream") for c in self.archetypes.get(a, ())):
            k.append("image")
        depth = any(f.startswith("DepthImage ") or (f.split()[1] in ("L", "-") and f.split()[2] in DEPTH_TYPES)
                    for f in self.formats)
        if depth or self.has("DepthImage:buffer"):
            k.append("depth")
        if self.points > 0:
            k.append("points")
        if self.has("Pinhole:image_from_camera"):
            k.append("pinhole")
        return k


def enum_names():
    import rerun as rr  # noqa: PLC0415

    return ({m.value: m.name for m in rr.ColorModel}, {m.value: m.name for m in rr.ChannelDatatype},
            {m.value: m.name for m in rr.PixelFormat})


BYTES = {"U8": 1, "I8": 1, "U16": 2, "I16": 2, "F16": 2, "U32": 4, "I32": 4, "F32": 4, "U64": 8, "I64": 8, "F64": 8}


def blob_sizes(col) -> list:
    """Per row of a list<blob> column: None (null row) or the sizes of its blobs."""
    import pyarrow.compute as pc  # noqa: PLC0415

    counts = pc.list_value_length(col).to_pylist()
    it = iter(pc.list_value_length(pc.list_flatten(col)).to_pylist())
    return [None if c is None else [next(it) for _ in range(c)] for c in counts]


def read_rrd(path: str) -> dict[str, Entity]:
    import numpy as np  # noqa: PLC0415 - rerun-sdk depends on both
    import pyarrow.compute as pc  # noqa: PLC0415
    from rerun.chunk import RrdReader  # noqa: PLC0415

    colour_models, datatypes, pixel_formats = enum_names()
    entities: dict[str, Entity] = {}
    for chunk in RrdReader(path).stream():
        e = entities.setdefault(chunk.entity_path, Entity(chunk.entity_path))
        rb = chunk.to_record_batch()
        fields = {f.name: {k.decode(): v.decode() for k, v in (f.metadata or {}).items()} for f in rb.schema}
        if chunk.is_static:
            for name, key in (("McapChannel:topic", "topic"), ("McapSchema:name", "schema"),
                              ("McapChannel:message_encoding", "encoding")):
                if name in fields:
                    v = rb.column(name).to_pylist()[-1]
                    setattr(e, key, v[0] if v else None)
            continue
        e.rows += chunk.num_rows
        for name, md in fields.items():
            kind = md.get("rerun:kind")
            if kind == "index":
                e.timelines.add(name)
                continue
            if kind != "data":
                continue
            col = rb.column(name)
            archetype = md.get("rerun:archetype", "").removeprefix("rerun.archetypes.")
            e.archetypes[archetype].add(name)
            e.nonnull[name] += len(col) - col.null_count
            ctype = md.get("rerun:component_type", "")
            if ctype in ("rerun.components.RotationQuat", "rerun.components.PoseRotationQuat"):
                q = np.asarray(pc.list_flatten(col).flatten().to_numpy(zero_copy_only=False)).reshape(-1, 4)
                zero = int((np.abs(q).sum(axis=1) == 0).sum())
                if zero:
                    e.problems.append(f"{zero} all-zero quaternion(s) in {name}: Rerun treats them as an "
                                      "invalid transform and hides the entity (write orientation w=1)")
            elif name == "Points3D:positions":
                e.points += len(pc.list_flatten(col))
            elif name == "Points3D:colors":
                values = pc.list_flatten(col)
                e.coloured_points += len(values)
                e.colours.update(pc.unique(values).to_pylist()[:1000])
            elif ctype == "rerun.components.TransformFrameId" and name.endswith(":frame"):
                e.frames.update(x for v in col.to_pylist() if v for x in v)
        if "Transform3D:child_frame" in fields and "Transform3D:parent_frame" in fields:
            for p, c in zip(rb.column("Transform3D:parent_frame").to_pylist(),
                            rb.column("Transform3D:child_frame").to_pylist()):
                if p and c:
                    e.transforms.add(f"{p[0]}->{c[0]}")
        for arch in ("Image", "DepthImage"):
            fmt_col, buf_col = f"{arch}:format", f"{arch}:buffer"
            if fmt_col not in fields:
                continue
            sizes = blob_sizes(rb.column(buf_col)) if buf_col in fields else None
            for i, f in enumerate(rb.column(fmt_col).to_pylist()):
                if not f:
                    continue
                f = f[0]
                cm = colour_models.get(f.get("color_model"), "-")
                dt = datatypes.get(f.get("channel_datatype"), str(f.get("channel_datatype")))
                pf = f.get("pixel_format")
                size = f"{f['width']}x{f['height']}"
                key = (f"{arch} pixel_format={pixel_formats.get(pf, pf)} {size}" if pf is not None
                       else f"{arch} {cm} {dt} {size}")
                e.formats[key] += 1
                if sizes and sizes[i] and pf is None and dt in BYTES:
                    need = f["width"] * f["height"] * CHANNELS.get(None if cm == "-" else cm, 1) * BYTES[dt]
                    if sizes[i][0] != need:
                        e.problems.append(f"{key}: image buffer of {sizes[i][0]} bytes, the format needs {need}")
    return entities


def mcap_channels(path: str):
    from rerun.chunk import McapReader  # noqa: PLC0415

    return McapReader(path).info().channels


def describe(e: Entity, messages: int | None) -> str:
    parts = []
    for arch in sorted(e.archetypes):
        comps = sorted(c.split(":", 1)[1] if ":" in c else c for c in e.archetypes[arch])
        parts.append(f"{arch}({','.join(comps)})")
    extra = []
    if e.formats:
        extra.append("formats " + "; ".join(f"{k} x{n}" for k, n in sorted(e.formats.items())))
    if e.points:
        extra.append(f"{e.points} points, {e.coloured_points} coloured"
                     + (f" ({len(e.colours)}{'+' if len(e.colours) >= 1000 else ''} distinct colours,"
                        f" e.g. #{min(e.colours):08x})" if e.colours else ""))
    if e.transforms:
        extra.append("transforms " + ", ".join(sorted(e.transforms)))
    if e.frames:
        extra.append("frame " + ", ".join(sorted(e.frames)))
    kinds = e.kinds()
    head = (f"{e.path}  [{e.schema or e.encoding or '?'}]"
            + (f" topic {e.topic!r}" if e.topic and e.topic != e.path else "")
            + f"  {messages if messages is not None else '?'} msgs -> {e.rows} rows"
            + (f"  kinds: {','.join(kinds)}" if kinds else ""))
    return head + "\n      " + " ".join(parts) + ("\n      " + "; ".join(extra) if extra else "")


def main() -> int:
    ap = argparse.ArgumentParser(
        description="Check an MCAP file with Rerun's importer (see the top of this file).",
        usage="%(prog)s FILE.mcap [--expect KIND=SUBSTRING ...] [--keep-rrd OUT.rrd] [--allow-check-problems]")
    ap.add_argument("mcap", metavar="FILE.mcap")
    ap.add_argument("--expect", action="append", default=[], metavar="KIND=SUBSTRING",
                    help=f"KIND one of {', '.join(KINDS)}; repeatable")
    ap.add_argument("--keep-rrd", metavar="OUT.rrd", help="keep the converted recording here")
    ap.add_argument("--allow-check-problems", action="store_true",
                    help="report topics that `rerun mcap check` marks PROBLEM without failing")
    args = ap.parse_args()
    expects = []
    for x in args.expect:
        kind, sep, sub = x.partition("=")
        if not sep or kind not in KINDS or not sub:
            ap.error(f"--expect {x!r}: want KIND=SUBSTRING with KIND one of {', '.join(KINDS)}")
        expects.append((kind, sub))
    t0 = time.monotonic()
    problems: list[str] = []
    notes: list[str] = []
    try:
        if not os.path.isfile(args.mcap):
            raise Fail(f"{args.mcap}: no such file")
        cli = rerun_cli()
        rc, out, logs = run(cli, "--version")
        version = out.split("(")[0].strip() or "rerun ?"

        # 1. rerun mcap check --full
        rc, out, logs = run(cli, "mcap", "check", "--full", args.mcap)
        errors = [m for lvl, m in logs if lvl == "ERROR"]
        if rc != 0:
            problems.append(f"`rerun mcap check --full` exited {rc}: " + ("; ".join(errors) or out.strip()[-500:]))
        table = parse_check_table(out)
        bad = [r for r in table if r[0] != "ok"]
        for status, topic, issues in bad:
            (notes if args.allow_check_problems else problems).append(
                f"`rerun mcap check`: {status} on {topic}: {issues}")
        if rc == 0 and not table:
            notes.append("could not read the table of `rerun mcap check` (a new output format?)")
        decode_errors = list(dict.fromkeys(errors if rc == 0 else []))

        # 2. rerun mcap convert
        with tempfile.TemporaryDirectory(prefix="check_rerun.") as tmp:
            rrd = args.keep_rrd or os.path.join(tmp, "out.rrd")
            rc, out, logs = run(cli, "mcap", "convert", args.mcap, "-o", rrd, "--application-id", "dexflow-check")
            errors = [m for lvl, m in logs if lvl == "ERROR"]
            warns = [m for lvl, m in logs if lvl in ("WARN", "OTHER")]
            if rc != 0:
                problems.append(f"`rerun mcap convert` exited {rc}: " + "; ".join(errors))
            for m in dict.fromkeys(decode_errors + errors):
                problems.append(f"Rerun import error: {short(m)}")
            for m in dict.fromkeys(warns):
                notes.append(f"Rerun warning: {short(m)}")
            if rc != 0 or not os.path.isfile(rrd) or any(m.startswith("Failed to load MCAP file") for m in errors):
                raise Fail("Rerun imported nothing")

            # 3. rerun rrd verify
            rc, out, logs = run(cli, "rrd", "verify", rrd)
            if rc != 0:
                lines = [m for _, m in logs if not m.startswith("Error: Verification failed")]
                problems.extend(f"`rerun rrd verify`: {short(verify_problem(m))}" for m in dict.fromkeys(lines))
                if not lines:
                    problems.append(f"`rerun rrd verify` exited {rc}")

            # 4. read it back
            try:
                entities = read_rrd(rrd)
            except Exception as ex:  # the reader raises ValueError for a recording without data
                raise Fail(f"Rerun could not read back the recording: {type(ex).__name__}: {ex}")
        by_topic = {e.topic: e for e in entities.values() if e.topic is not None}
        counts = {}
        for ch in mcap_channels(args.mcap):
            counts[ch.topic] = ch.message_count
            if ch.message_count is None:
                notes.append(f"channel {ch.topic!r}: the file has no message count for it, not compared")
            if not ch.message_count:
                continue
            schema = ch.schema.name if ch.schema else None
            e = by_topic.get(ch.topic)
            if e is None:
                problems.append(f"channel {ch.topic!r} ({schema or ch.message_encoding}): "
                                f"{ch.message_count} messages, Rerun made no entity of it")
                continue
            if e.rows == 0:
                problems.append(f"{e.path} ({schema}): {ch.message_count} messages, no rows imported")
                continue
            needs = SCHEMA_NEEDS.get(schema or "", ())
            missing = [c for c in needs if not e.has(c)]
            if missing:
                problems.append(f"{e.path} ({schema}): Rerun did not produce {', '.join(missing)}")
            data_rows = (min(e.nonnull.get(c, 0) for c in needs) if needs
                         else max(e.nonnull.values(), default=0))
            if schema not in MANY_ROWS and data_rows < ch.message_count:
                problems.append(f"{e.path} ({schema}): {ch.message_count} messages but only {data_rows} "
                                "rows with data: messages were dropped")
        for e in entities.values():
            problems.extend(f"{e.path}: {p}" for p in dict.fromkeys(e.problems))
            if e.coloured_points > 1 and e.colours == {0xFFFFFFFF}:
                notes.append(f"{e.path}: every point is white: FLOAT32 colour fields must be in [0,1]"
                             " (Rerun clamps larger values)")

        # report
        shown = [e for e in entities.values() if e.topic is not None]
        timelines = sorted(set().union(*(e.timelines for e in shown)))
        print(f"{version}: {args.mcap}: {len(shown)} entities from {len(counts)} channels;"
              f" timelines {', '.join(timelines) or '-'}")
        for e in sorted(shown, key=lambda e: e.path):
            print("  " + describe(e, counts.get(e.topic)))
        for kind, sub in expects:
            hits = [e.path for e in shown if (sub in e.path or sub in (e.topic or "")) and kind in e.kinds()]
            if hits:
                print(f"  expect {kind}={sub}: met by {', '.join(sorted(hits))}")
            else:
                near = [f"{e.path} [{','.join(e.kinds()) or 'no kind'}]" for e in shown
                        if sub in e.path or sub in (e.topic or "")]
                problems.append(f"expect {kind}={sub}: no entity matching {sub!r} has {kind}"
                                + (f"; matching: {', '.join(near)}" if near
                                   else "; no entity path or topic contains it"))
    except Fail as ex:
        problems.append(str(ex))
    except subprocess.TimeoutExpired as ex:
        problems.append(f"the rerun CLI timed out: {ex}")
    for n in notes:
        print(f"  note: {n}")
    took = time.monotonic() - t0
    if problems:
        print(f"FAILED ({len(problems)} problem{'s' if len(problems) != 1 else ''}, {took:.1f}s):")
        for p in problems[:40]:
            print(f"  - {p}")
        if len(problems) > 40:
            print(f"  ... and {len(problems) - 40} more")
        return 1
    print(f"OK: Rerun imported {args.mcap}: {len(shown)} entities"
          + (f", {len(expects)} expectation{'s' if len(expects) != 1 else ''} met" if expects else "")
          + f" ({took:.1f}s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
