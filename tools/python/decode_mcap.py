#!/usr/bin/env python3
"""Independent decoder of a dexflow MCAP recording, with the Python `mcap` and `protobuf` packages only.

usage: decode_mcap.py FILE.mcap [--json]

For every channel whose message encoding is `protobuf`, builds the message class from the schema's
FileDescriptorSet in the file (a descriptor pool per schema, google.protobuf.message_factory), parses
every message and reports per topic: schema, message count and a sample of the decoded fields.

dexflow appends a `dexflow.Extension` (field numbers 1000 and up) to the messages on Foxglove channels,
after the Foxglove message. Its class is built from the schema data of any `dexflow.*` channel in the
file (the whole dexflow.proto is in each), or, with none, from schemas/proto/dexflow.proto of this
repository, or, without that file, from the copy of it below (BUILTIN_DEXFLOW). Checks, per message:
  - it parses with its schema;
  - Foxglove schemas: the fields >= 1000 come after all the others and are what the protobuf runtime
    reports as unknown fields of the Foxglove message (a viewer skips them); they parse as
    dexflow.Extension with no field unknown to it; the channels dexflow always extends
    (EXTENDED_SCHEMAS) carry one on every message;
  - the dexflow header (the extension's, or the `header` field of a dexflow.* message):
    capture_ns == the MCAP log time (not on topics ending in `/depth`: there the header is the
    colour frame's and the log time the depth capture), seq & 0xffffffff == the MCAP sequence,
    publish_ns == the MCAP publish time;
  - dexflow.* schemas: the channel's message and dexflow.Header as dexflow.proto declares them (a
    note when not); no field unknown to the schema; the FrameName strings (StreamSkew.names,
    CorrectionEvent.source and .note) at most 32 bytes;
  - the Foxglove `timestamp` == the log time (when the log time fits a uint32 of seconds);
  - foxglove.RawImage: len(data) == step * height, and step >= width * bytes per pixel for rgb8,
    16UC1 and the other known encodings;
  - foxglove.PointCloud: point_stride > 0 and len(data) % point_stride == 0.
Exits 1 listing the problems, or 0 printing `OK: N messages on M channels decoded`.

  --json   print the summary as JSON instead: {"messages", "channels", "topics": {topic: {"schema",
           "count", "extension", "sample", ...}}, "problems", "notes", ...} (same exit status).

Needs: mcap, protobuf (bash tools/setup.sh installs them).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import re
import sys
from pathlib import Path

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError
from google.protobuf.unknown_fields import UnknownFieldSet
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

EXTENSION_FIRST_FIELD = 1000
# Foxglove schemas dexflow appends an extension to on every message (FrameTransforms and
# CameraCalibration carry none).
EXTENDED_SCHEMAS = {
    "foxglove.PoseInFrame",
    "foxglove.PosesInFrame",
    "foxglove.RawImage",
    "foxglove.PointCloud",
    "foxglove.JointStates",
}
# foxglove.RawImage encodings -> bytes per pixel.
BYTES_PER_PIXEL = {
    "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3,
    "mono16": 2, "16UC1": 2, "32FC1": 4,
}
# String fields of dexflow.* messages that hold a dexflow FrameName (32 bytes of UTF-8; dexflow cuts
# a longer one, so it would not read back as written).
FRAME_NAME_BYTES = 32
FRAME_NAME_FIELDS = {
    "dexflow.StreamSkew": ("names",),
    "dexflow.CorrectionEvent": ("source", "note"),
}
MAX_PROBLEMS_SHOWN = 100
LOG_TIME_FITS_TIMESTAMP = (1 << 32) * 1_000_000_000

# dexflow.proto's messages as (name, [(field, number, type, repeated, message type)]): what
# runtime/src/record/proto.rs declares (schemas/proto/dexflow.proto is generated from it). Used when
# that file is not at hand; a note says when the two differ.
T = FieldDescriptor
BUILTIN_DEXFLOW = [
    ("Header", [
        ("seq", 1, T.TYPE_UINT64, False, None),
        ("capture_ns", 2, T.TYPE_UINT64, False, None),
        ("origin_ns", 3, T.TYPE_UINT64, False, None),
        ("publish_ns", 4, T.TYPE_UINT64, False, None),
    ]),
    ("RgbdInfo", [
        ("color_encoding", 1, T.TYPE_UINT32, False, None),
        ("depth_encoding", 2, T.TYPE_UINT32, False, None),
        ("has_depth", 3, T.TYPE_UINT32, False, None),
        ("reserved", 4, T.TYPE_UINT32, False, None),
        ("depth_capture_ns", 5, T.TYPE_UINT64, False, None),
        ("depth_scale_m", 6, T.TYPE_DOUBLE, False, None),
        ("fx", 7, T.TYPE_DOUBLE, False, None),
        ("fy", 8, T.TYPE_DOUBLE, False, None),
        ("cx", 9, T.TYPE_DOUBLE, False, None),
        ("cy", 10, T.TYPE_DOUBLE, False, None),
    ]),
    ("Extension", [
        ("header", 1000, T.TYPE_MESSAGE, False, "Header"),
        ("type_name", 1999, T.TYPE_STRING, False, None),
        ("child_frame_id", 1002, T.TYPE_STRING, False, None),
        ("side", 1003, T.TYPE_UINT32, False, None),
        ("reserved", 1004, T.TYPE_UINT32, True, None),
        ("rgbd", 1005, T.TYPE_MESSAGE, False, "RgbdInfo"),
        ("count", 1006, T.TYPE_UINT32, False, None),
        ("ee", 1007, T.TYPE_DOUBLE, True, None),
        ("mode", 1008, T.TYPE_UINT32, False, None),
        ("flags", 1009, T.TYPE_UINT32, True, None),
    ]),
    ("ActionChunk", [
        ("header", 1, T.TYPE_MESSAGE, False, "Header"),
        ("horizon", 2, T.TYPE_UINT32, False, None),
        ("execute", 3, T.TYPE_UINT32, False, None),
        ("observation_ns", 4, T.TYPE_UINT64, True, None),
        ("action_dim", 5, T.TYPE_UINT32, False, None),
        ("actions", 6, T.TYPE_FLOAT, True, None),
    ]),
    ("StreamSkew", [
        ("header", 1, T.TYPE_MESSAGE, False, "Header"),
        ("count", 2, T.TYPE_UINT32, False, None),
        ("missing", 3, T.TYPE_UINT32, False, None),
        ("spread_ns", 4, T.TYPE_SINT64, False, None),
        ("names", 5, T.TYPE_STRING, True, None),
        ("offset_ns", 6, T.TYPE_SINT64, True, None),
    ]),
    ("CorrectionEvent", [
        ("header", 1, T.TYPE_MESSAGE, False, "Header"),
        ("kind", 2, T.TYPE_UINT32, False, None),
        ("targets", 3, T.TYPE_UINT32, False, None),
        ("source", 4, T.TYPE_STRING, False, None),
        ("note", 5, T.TYPE_STRING, False, None),
        ("type_name", 15, T.TYPE_STRING, False, None),
    ]),
    ("RetargetStatus", [
        ("header", 1, T.TYPE_MESSAGE, False, "Header"),
        ("fingertip_error_mm", 2, T.TYPE_FLOAT, True, None),
        ("arm_position_error_mm", 3, T.TYPE_FLOAT, True, None),
        ("arm_orientation_error_deg", 4, T.TYPE_FLOAT, True, None),
        ("hand_flags", 5, T.TYPE_UINT32, True, None),
        ("arm_flags", 6, T.TYPE_UINT32, True, None),
        ("hand_iterations", 7, T.TYPE_UINT32, True, None),
        ("arm_iterations", 8, T.TYPE_UINT32, True, None),
        ("solve_us", 9, T.TYPE_UINT32, False, None),
        ("reserved", 10, T.TYPE_UINT32, False, None),
        ("type_name", 15, T.TYPE_STRING, False, None),
    ]),
]


SCALAR_TYPES = {
    "double": T.TYPE_DOUBLE, "float": T.TYPE_FLOAT, "int64": T.TYPE_INT64, "uint64": T.TYPE_UINT64,
    "int32": T.TYPE_INT32, "uint32": T.TYPE_UINT32, "sint32": T.TYPE_SINT32, "sint64": T.TYPE_SINT64,
    "fixed32": T.TYPE_FIXED32, "fixed64": T.TYPE_FIXED64, "sfixed32": T.TYPE_SFIXED32,
    "sfixed64": T.TYPE_SFIXED64, "bool": T.TYPE_BOOL, "string": T.TYPE_STRING, "bytes": T.TYPE_BYTES,
}
DEXFLOW_PROTO = Path(__file__).resolve().parents[2] / "schemas" / "proto" / "dexflow.proto"


def parse_dexflow_proto(text: str) -> list:
    """The messages of the generated dexflow.proto (flat messages of `[repeated] type name = N;`
    lines), in the form of BUILTIN_DEXFLOW."""
    messages, current = [], None
    for raw in text.splitlines():
        line = raw.split("//", 1)[0].strip()
        if not line or line.startswith(("syntax", "package")):
            continue
        if m := re.fullmatch(r"message\s+(\w+)\s*\{", line):
            current = (m.group(1), [])
            messages.append(current)
        elif line == "}":
            current = None
        elif current and (m := re.fullmatch(r"(repeated\s+)?(\w+)\s+(\w+)\s*=\s*(\d+)\s*;", line)):
            repeated, ftype, name, number = m.groups()
            scalar = SCALAR_TYPES.get(ftype)
            current[1].append((name, int(number), scalar or T.TYPE_MESSAGE, bool(repeated),
                               None if scalar else ftype))
        else:
            raise ValueError(f"unexpected line in dexflow.proto: {raw!r}")
    return messages


def builtin_dexflow_set(notes: list[str]) -> tuple[descriptor_pb2.FileDescriptorSet, str]:
    """dexflow.proto's descriptor: from schemas/proto/dexflow.proto in the repository when it is there
    (it is generated from the Rust side), else from the copy in this script."""
    messages, source = BUILTIN_DEXFLOW, "this script's copy of dexflow.proto"
    try:
        parsed = parse_dexflow_proto(DEXFLOW_PROTO.read_text())
        if parsed != BUILTIN_DEXFLOW:
            notes.append(f"BUILTIN_DEXFLOW in {Path(__file__).name} differs from {DEXFLOW_PROTO}: update it")
        messages, source = parsed, str(DEXFLOW_PROTO)
    except FileNotFoundError:
        pass
    except ValueError as e:
        notes.append(f"{DEXFLOW_PROTO}: {e}; using this script's copy")
    f = descriptor_pb2.FileDescriptorProto(name="dexflow.proto", package="dexflow", syntax="proto3")
    for name, fields in messages:
        m = f.message_type.add(name=name)
        for fname, number, ftype, repeated, type_name in fields:
            fd = m.field.add(name=fname, number=number, type=ftype)
            fd.label = T.LABEL_REPEATED if repeated else T.LABEL_OPTIONAL
            if type_name:
                fd.type_name = f".dexflow.{type_name}"
    return descriptor_pb2.FileDescriptorSet(file=[f]), source


def message_class(fds: descriptor_pb2.FileDescriptorSet, name: str):
    """The class of message `name` (package.Name) built from a FileDescriptorSet alone."""
    pool = descriptor_pool.DescriptorPool()
    files = {f.name: f for f in fds.file}
    added: set[str] = set()

    def add(f, stack=()):
        if f.name in added:
            return
        if f.name in stack:
            raise ValueError(f"import cycle through {f.name}")
        for dep in f.dependency:
            if dep not in files:
                raise ValueError(f"{f.name} imports {dep}, which the schema does not contain")
            add(files[dep], stack + (f.name,))
        pool.Add(f)
        added.add(f.name)

    for f in fds.file:  # in dependency order, whatever order the set lists them in
        add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def field_table(fds: descriptor_pb2.FileDescriptorSet, name: str) -> dict:
    for f in fds.file:
        for m in f.message_type:
            if f"{f.package}.{m.name}" == name:
                return {fd.number: (fd.name, fd.type, fd.label) for fd in m.field}
    return {}


def varint(data: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        if i >= len(data):
            raise ValueError("a varint runs past the end")
        b = data[i]
        i += 1
        v |= (b & 0x7F) << shift
        if not b & 0x80:
            return v, i
        shift += 7
        if shift >= 70:
            raise ValueError("a varint of more than 10 bytes")


def top_level_fields(data: bytes) -> list[tuple[int, int, int]]:
    """(field number, wire type, offset) of every top-level field, walking the wire format by hand."""
    out, i = [], 0
    while i < len(data):
        start = i
        tag, i = varint(data, i)
        number, wire = tag >> 3, tag & 7
        if number == 0:
            raise ValueError(f"field number 0 at byte {start}")
        if wire == 0:
            _, i = varint(data, i)
        elif wire == 1:
            i += 8
        elif wire == 2:
            n, i = varint(data, i)
            i += n
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"wire type {wire} at byte {start}")
        if i > len(data):
            raise ValueError(f"field {number} at byte {start} runs past the end")
        out.append((number, wire, start))
    return out


def unknown_numbers(msg) -> list[int]:
    return sorted({f.field_number for f in UnknownFieldSet(msg)})


def is_repeated(fd) -> bool:
    r = getattr(fd, "is_repeated", None)
    return r if isinstance(r, bool) else fd.label == T.LABEL_REPEATED


def summarize(msg, items: int = 4) -> dict:
    """The set fields of a message, shortened for a report (bytes as sizes, long lists cut)."""

    def scalar(fd, v):
        if fd.type == T.TYPE_MESSAGE:
            return summarize(v, items)
        if fd.type == T.TYPE_BYTES:
            return f"<{len(v)} bytes>"
        if isinstance(v, float) and not math.isfinite(v):
            return repr(v)
        if isinstance(v, str) and len(v) > 48:
            return v[:45] + "..."
        return v

    out = {}
    for fd, v in msg.ListFields():
        if is_repeated(fd):
            vals = [scalar(fd, x) for x in list(v)[:items]]
            if len(v) > items:
                vals.append(f"... {len(v)} in all")
            out[fd.name] = vals
        else:
            out[fd.name] = scalar(fd, v)
    return out


class Decoder:
    def __init__(self, path: str):
        self.path = path
        self.problems: list[str] = []
        self.notes: list[str] = []
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.classes: dict[int, object] = {}  # schema id -> class, or an error string
        self.topics: dict[str, dict] = {}
        self.skipped: collections.Counter = collections.Counter()
        self.messages = 0
        self.decoded_channels: set[int] = set()
        self.extension_cls = None
        self.extension_source = "nothing (the file was not read)"
        self.builtin = None  # dexflow.proto's FileDescriptorSet (load_extension)
        self.builtin_source = ""

    def problem(self, text: str):
        self.problems.append(text)

    # -- the dexflow.Extension class ---------------------------------------------------------
    def load_extension(self):
        """From the schema of a dexflow.* channel in the file, else from BUILTIN_DEXFLOW."""
        builtin, builtin_source = builtin_dexflow_set(self.notes)
        self.builtin, self.builtin_source = builtin, builtin_source
        for s in self.schemas.values():
            if s.encoding != "protobuf" or not s.name.startswith("dexflow."):
                continue
            try:
                fds = descriptor_pb2.FileDescriptorSet.FromString(s.data)
                if not field_table(fds, "dexflow.Extension"):
                    continue  # some other dexflow.* schema
                self.extension_cls = message_class(fds, "dexflow.Extension")
            except Exception as e:  # noqa: BLE001 - any failure means: not usable
                self.notes.append(f"schema {s.name!r} (id {s.id}): dexflow.Extension not buildable: {e}")
                continue
            self.extension_source = f"schema {s.name} (id {s.id})"
            for name in ("dexflow.Header", "dexflow.RgbdInfo", "dexflow.Extension"):
                theirs, ours = field_table(fds, name), field_table(builtin, name)
                if theirs != ours:
                    self.notes.append(f"{name} in the file differs from {builtin_source}")
            return
        self.extension_cls = message_class(builtin, "dexflow.Extension")
        self.extension_source = f"{builtin_source} (no dexflow.* channel in the file)"

    # -- per channel -------------------------------------------------------------------------
    def class_of(self, ch: Channel):
        if ch.schema_id not in self.classes:
            s = self.schemas.get(ch.schema_id)
            if s is None:
                cls = f"schema {ch.schema_id} is not in the file" if ch.schema_id else "no schema"
            elif s.encoding != "protobuf":
                cls = f"schema encoding {s.encoding!r}, expected 'protobuf'"
            else:
                try:
                    fds = descriptor_pb2.FileDescriptorSet.FromString(s.data)
                    cls = message_class(fds, s.name)
                except Exception as e:  # noqa: BLE001
                    cls = f"schema {s.name!r} does not build: {type(e).__name__}: {e}"
                else:
                    self.compare_dexflow_schema(s, fds)
            self.classes[ch.schema_id] = cls
        return self.classes[ch.schema_id]

    def compare_dexflow_schema(self, s: Schema, fds):
        """A dexflow.* channel's message (and the header it holds) against dexflow.proto."""
        if not s.name.startswith("dexflow.") or self.builtin is None:
            return
        for name in (s.name, "dexflow.Header"):
            theirs, ours = field_table(fds, name), field_table(self.builtin, name)
            if not ours:
                self.notes.append(f"schema {s.name!r} (id {s.id}): {name} is not in {self.builtin_source}")
            elif theirs != ours:
                self.notes.append(f"schema {s.name!r} (id {s.id}): {name} differs from {self.builtin_source}")

    def topic_entry(self, ch: Channel) -> dict:
        s = self.schemas.get(ch.schema_id)
        return self.topics.setdefault(ch.topic, {
            "schema": s.name if s else None,
            "count": 0,
            "extension": 0,
            "sample": None,
            "sample_extension": None,
        })

    # -- per message -------------------------------------------------------------------------
    def check_header(self, where: str, topic: str, h, m: Message):
        if not topic.endswith("/depth") and h.capture_ns != m.log_time:
            self.problem(f"{where}: header.capture_ns {h.capture_ns} != log_time {m.log_time}")
        if m.sequence != h.seq & 0xFFFFFFFF:
            self.problem(f"{where}: MCAP sequence {m.sequence} != header.seq & 0xffffffff = "
                         f"{h.seq & 0xFFFFFFFF} (seq {h.seq})")
        if h.publish_ns != m.publish_time:
            self.problem(f"{where}: header.publish_ns {h.publish_ns} != publish_time {m.publish_time}")

    def message(self, m: Message):
        ch = self.channels.get(m.channel_id)
        if ch is None:
            self.problem(f"a message on channel {m.channel_id}, which is not defined before it")
            return
        if ch.message_encoding != "protobuf":
            self.skipped[f"{ch.topic} ({ch.message_encoding})"] += 1
            return
        self.messages += 1
        self.decoded_channels.add(ch.id)
        entry = self.topic_entry(ch)
        index = entry["count"]
        entry["count"] += 1
        where = f"{ch.topic} #{index}"
        cls = self.class_of(ch)
        schema = entry["schema"]
        if isinstance(cls, str):
            self.problem(f"{where}: cannot decode: {cls}")
            return
        try:
            msg = cls.FromString(m.data)
        except DecodeError as e:
            self.problem(f"{where}: does not parse as {schema}: {e}")
            return
        if entry["sample"] is None:
            entry["sample"] = summarize(msg)

        if schema.startswith("dexflow."):
            if unknown_numbers(msg):
                self.problem(f"{where}: fields {unknown_numbers(msg)} unknown to {schema}")
            if "header" in cls.DESCRIPTOR.fields_by_name:
                if msg.HasField("header"):
                    self.check_header(where, ch.topic, msg.header, m)
                else:
                    self.problem(f"{where}: {schema} without a header")
            for field in FRAME_NAME_FIELDS.get(schema, ()):
                values = getattr(msg, field)
                for v in [values] if isinstance(values, str) else values:
                    if len(v.encode()) > FRAME_NAME_BYTES:
                        self.problem(f"{where}: {field} of {len(v.encode())} bytes, more than a dexflow "
                                     f"FrameName holds ({FRAME_NAME_BYTES}): {v[:40]!r}")
        else:
            self.foxglove_extension(where, ch, schema, msg, m, entry)

        if "timestamp" in cls.DESCRIPTOR.fields_by_name and msg.HasField("timestamp"):
            t = msg.timestamp
            secs, nanos = (t.seconds, t.nanos) if hasattr(t, "seconds") else (t.sec, t.nsec)
            if m.log_time < LOG_TIME_FITS_TIMESTAMP and secs * 1_000_000_000 + nanos != m.log_time:
                self.problem(f"{where}: timestamp {secs}.{nanos:09d} != log_time {m.log_time}")
        if schema == "foxglove.RawImage":
            if len(msg.data) != msg.step * msg.height:
                self.problem(f"{where}: RawImage data is {len(msg.data)} bytes, step*height = "
                             f"{msg.step}*{msg.height} = {msg.step * msg.height}")
            bpp = BYTES_PER_PIXEL.get(msg.encoding)
            if bpp is None:
                self.problem(f"{where}: RawImage encoding {msg.encoding!r} is not one this script knows")
            elif msg.step < msg.width * bpp:
                self.problem(f"{where}: RawImage step {msg.step} < width*{bpp} = {msg.width * bpp} "
                             f"for {msg.encoding}")
        elif schema == "foxglove.PointCloud":
            if msg.point_stride == 0 or len(msg.data) % msg.point_stride:
                self.problem(f"{where}: PointCloud data of {len(msg.data)} bytes is not a multiple of "
                             f"point_stride {msg.point_stride}")

    def foxglove_extension(self, where, ch, schema, msg, m, entry):
        try:
            fields = top_level_fields(m.data)
        except ValueError as e:
            self.problem(f"{where}: the wire format does not walk: {e}")
            return
        high = [(n, off) for n, _, off in fields if n >= EXTENSION_FIRST_FIELD]
        unknown = unknown_numbers(msg)
        low_unknown = [n for n in unknown if n < EXTENSION_FIRST_FIELD]
        if low_unknown:
            self.problem(f"{where}: fields {low_unknown} are unknown to {schema}")
        if not high:
            if schema in EXTENDED_SCHEMAS:
                self.problem(f"{where}: no dexflow.Extension after the {schema} message")
            return
        start = high[0][1]
        if any(n < EXTENSION_FIRST_FIELD for n, _, off in fields if off > start):
            self.problem(f"{where}: Foxglove fields after the extension (it must be appended)")
        if sorted({n for n, _ in high}) != [n for n in unknown if n >= EXTENSION_FIRST_FIELD]:
            self.problem(f"{where}: the extension fields {sorted({n for n, _ in high})} are not what the "
                         f"protobuf runtime reports as unknown fields of {schema} ({unknown})")
        try:
            ext = self.extension_cls.FromString(m.data[start:])
        except DecodeError as e:
            self.problem(f"{where}: the extension does not parse as dexflow.Extension: {e}")
            return
        entry["extension"] += 1
        if entry["sample_extension"] is None:
            entry["sample_extension"] = summarize(ext)
        if unknown_numbers(ext):
            self.problem(f"{where}: extension fields {unknown_numbers(ext)} unknown to dexflow.Extension")
        if not ext.type_name:
            self.problem(f"{where}: the extension has no type_name")
        if not ext.HasField("header"):
            self.problem(f"{where}: the extension has no header")
        else:
            self.check_header(where, ch.topic, ext.header, m)

    # -- the file ----------------------------------------------------------------------------
    def run(self) -> bool:
        try:
            with open(self.path, "rb") as f:  # pass 1: the schemas (for dexflow.Extension)
                for r in StreamReader(f, validate_crcs=True).records:
                    if isinstance(r, Schema):
                        self.schemas[r.id] = r
            self.load_extension()
            with open(self.path, "rb") as f:  # pass 2: the messages, in file order
                for r in StreamReader(f, validate_crcs=True).records:
                    if isinstance(r, Schema):
                        self.schemas[r.id] = r
                    elif isinstance(r, Channel):
                        self.channels[r.id] = r
                    elif isinstance(r, Message):
                        self.message(r)
        except Exception as e:  # noqa: BLE001 - the package raises its own types on bad files
            self.problem(f"unreadable: {type(e).__name__}: {e}")
            return False
        return not self.problems

    def summary(self) -> dict:
        return {
            "file": self.path,
            "ok": not self.problems,
            "messages": self.messages,
            "channels": len(self.decoded_channels),
            "topics": self.topics,
            "skipped": dict(self.skipped),
            "extension_schema": self.extension_source,
            "problems": self.problems,
            "notes": self.notes,
        }

    def report(self) -> str:
        lines = [f"{self.path}: {len(self.topics)} topics; dexflow.Extension from {self.extension_source}"]
        width = max((len(t) for t in self.topics), default=0)
        for topic in sorted(self.topics):
            e = self.topics[topic]
            ext = f", extension on {e['extension']}" if e["extension"] else ""
            lines.append(f"  {topic:<{width}}  {e['schema']}  {e['count']} messages{ext}")
            if e["sample"] is not None:
                lines.append(f"      sample:    {json.dumps(e['sample'], separators=(',', ':'))}")
            if e["sample_extension"] is not None:
                lines.append(f"      extension: {json.dumps(e['sample_extension'], separators=(',', ':'))}")
        for name, n in sorted(self.skipped.items()):
            lines.append(f"  skipped (not protobuf): {name}: {n} messages")
        for note in self.notes:
            lines.append(f"note: {note}")
        if self.problems:
            lines.append(f"{len(self.problems)} problems:")
            lines += [f"  {p}" for p in self.problems[:MAX_PROBLEMS_SHOWN]]
            if len(self.problems) > MAX_PROBLEMS_SHOWN:
                lines.append(f"  ... and {len(self.problems) - MAX_PROBLEMS_SHOWN} more")
        else:
            lines.append(f"OK: {self.messages} messages on {len(self.decoded_channels)} channels decoded")
        return "\n".join(lines)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description="Decode every protobuf message of a dexflow MCAP file.")
    p.add_argument("file", help="the .mcap file")
    p.add_argument("--json", action="store_true", help="print the per-topic summary as JSON")
    args = p.parse_args(argv)
    d = Decoder(args.file)
    ok = d.run()
    if args.json:
        print(json.dumps(d.summary(), indent=1, sort_keys=True))
        for problem in d.problems[:MAX_PROBLEMS_SHOWN]:
            print(problem, file=sys.stderr)
    else:
        print(d.report())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
