#!/usr/bin/env python3
"""Write a small MCAP file of Foxglove well-known protobuf schemas, the way dexflow records them.

    python3 tools/python/make_foxglove_mcap.py OUT.mcap [--messages N] [--no-extra-field]

It exists to develop and prove the independent checks (check_mcap.py in ../shared/tools/ from the
repository root, and check_rerun.py beside this file) without the Rust side. Schema encoding "protobuf", message
encoding "protobuf", schema data = a serialized FileDescriptorSet (the file and its imports), built
from the `foxglove-schemas-protobuf` package. Channels (N messages each, 10 Hz, default N=3):

    /demo/rig/chest             foxglove.PoseInFrame        frame "world"
    /demo/rig/hands             foxglove.PosesInFrame       frame "world", two poses
    /demo/tf                    foxglove.FrameTransforms    world->rig, rig->camera_color
    /demo/rig/rgbd/color        foxglove.RawImage           rgb8 64x36, frame "camera_color"
    /demo/rig/rgbd/depth        foxglove.RawImage           16UC1 64x36 (millimetres), frame "camera_color"
    /demo/rig/rgbd/calibration  foxglove.CameraCalibration  64x36 pinhole, frame "camera_color"
    /demo/cloud/points          foxglove.PointCloud         x,y,z,red,green,blue FLOAT32, stride 24,
                                                             colours in [0,1], frame "world", identity
                                                             pose with position and orientation present
    /demo/rig/joints            foxglove.JointStates        two joints
    /demo/heartbeat             dexflow.DemoHeartbeat       a project-own protobuf schema
    /demo/status                JSON (no schema)

Unless --no-extra-field, the first message of every Foxglove channel carries an unknown protobuf
field number 1000 (length-delimited bytes) appended to the serialized message, as dexflow's
messages may: a conforming reader skips it (the check is that the file still imports cleanly).
Deterministic: the same arguments give the same bytes. Needs: mcap, protobuf,
foxglove-schemas-protobuf (tools/setup.sh installs them).
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.writer import CompressionType, Writer

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

T0_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z
PERIOD_NS = 100_000_000
WIDTH, HEIGHT = 64, 36
EXTRA_FIELD_NUMBER = 1000
EXTRA_FIELD_PAYLOAD = b"dexflow-extra-field"


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def extra_field(number: int = EXTRA_FIELD_NUMBER, payload: bytes = EXTRA_FIELD_PAYLOAD) -> bytes:
    """A length-delimited (wire type 2) field, to append to a serialized message."""
    return varint(number << 3 | 2) + varint(len(payload)) + payload


def descriptor_set(file_descriptor) -> bytes:
    """The FileDescriptorSet of a file and its transitive imports, imports first."""
    fds, seen = FileDescriptorSet(), set()

    def add(fd):
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(file_descriptor)
    return fds.SerializeToString()


def heartbeat_class():
    """A project-own schema, dexflow.DemoHeartbeat {uint64 seq = 1; string node = 2; double load = 3;}."""
    fdp = descriptor_pb2.FileDescriptorProto(name="dexflow/demo_heartbeat.proto", package="dexflow",
                                             syntax="proto3")
    m = fdp.message_type.add(name="DemoHeartbeat")
    F = descriptor_pb2.FieldDescriptorProto
    m.field.add(name="seq", number=1, type=F.TYPE_UINT64, label=F.LABEL_OPTIONAL)
    m.field.add(name="node", number=2, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL)
    m.field.add(name="load", number=3, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    fd = pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("dexflow.DemoHeartbeat")), fd


def stamp(msg_timestamp, t_ns: int) -> None:
    msg_timestamp.seconds, msg_timestamp.nanos = divmod(t_ns, 1_000_000_000)


def set_pose(pose, x: float, y: float, z: float, yaw: float) -> None:
    pose.position.x, pose.position.y, pose.position.z = x, y, z
    pose.orientation.x, pose.orientation.y = 0.0, 0.0
    pose.orientation.z, pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)


def pose_in_frame(i: int, t: int) -> PoseInFrame:
    m = PoseInFrame(frame_id="world")
    stamp(m.timestamp, t)
    set_pose(m.pose, 0.1 * i, 0.0, 1.2, 0.1 * i)
    return m


def poses_in_frame(i: int, t: int) -> PosesInFrame:
    m = PosesInFrame(frame_id="world")
    stamp(m.timestamp, t)
    set_pose(m.poses.add(), 0.3, 0.2 + 0.01 * i, 1.0, 0.0)
    set_pose(m.poses.add(), 0.3, -0.2 - 0.01 * i, 1.0, 0.0)
    return m


def frame_transforms(i: int, t: int) -> FrameTransforms:
    m = FrameTransforms()
    for parent, child, (x, y, z) in (("world", "rig", (0.0, 0.0, 1.0 + 0.01 * i)),
                                     ("rig", "camera_color", (0.1, 0.0, 0.3))):
        tf = m.transforms.add(parent_frame_id=parent, child_frame_id=child)
        stamp(tf.timestamp, t)
        tf.translation.x, tf.translation.y, tf.translation.z = x, y, z
        tf.rotation.w = 1.0
    return m


def color_image(i: int, t: int) -> RawImage:
    px = bytearray()
    for v in range(HEIGHT):
        for u in range(WIDTH):
            px += bytes(((u * 4 + i * 10) % 256, v * 7 % 256, 128))
    m = RawImage(frame_id="camera_color", width=WIDTH, height=HEIGHT, encoding="rgb8", step=WIDTH * 3,
                 data=bytes(px))
    stamp(m.timestamp, t)
    return m


def depth_image(i: int, t: int) -> RawImage:
    mm = [500 + 20 * u + 10 * v + i for v in range(HEIGHT) for u in range(WIDTH)]
    m = RawImage(frame_id="camera_color", width=WIDTH, height=HEIGHT, encoding="16UC1", step=WIDTH * 2,
                 data=struct.pack(f"<{len(mm)}H", *mm))
    stamp(m.timestamp, t)
    return m


def calibration(i: int, t: int) -> CameraCalibration:
    f, cx, cy = 50.0, WIDTH / 2, HEIGHT / 2
    m = CameraCalibration(frame_id="camera_color", width=WIDTH, height=HEIGHT, distortion_model="plumb_bob",
                          D=[0.0] * 5, K=[f, 0, cx, 0, f, cy, 0, 0, 1], R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                          P=[f, 0, cx, 0, 0, f, cy, 0, 0, 0, 1, 0])
    stamp(m.timestamp, t)
    return m


def point_cloud(i: int, t: int, n: int = 100) -> PointCloud:
    m = PointCloud(frame_id="world", point_stride=24)
    stamp(m.timestamp, t)
    m.pose.position.SetInParent()  # present though zero: Rerun turns an absent position into a null
    m.pose.orientation.w = 1.0
    for k, name in enumerate(("x", "y", "z", "red", "green", "blue")):
        m.fields.add(name=name, offset=4 * k, type=PackedElementField.FLOAT32)
    data = bytearray()
    for k in range(n):
        a = 2 * math.pi * k / n
        data += struct.pack("<6f", math.cos(a), math.sin(a), 0.5 + 0.01 * i, k / n, 1.0 - k / n, 0.5)
    m.data = bytes(data)
    return m


def joint_states(i: int, t: int) -> JointStates:
    m = JointStates()
    stamp(m.timestamp, t)
    for name, pos in (("shoulder", 0.1 * i), ("elbow", -0.2 * i)):
        m.joints.add(name=name, position=pos, velocity=1.0, effort=0.5)
    return m


FOXGLOVE_CHANNELS = [
    ("/demo/rig/chest", PoseInFrame, pose_in_frame),
    ("/demo/rig/hands", PosesInFrame, poses_in_frame),
    ("/demo/tf", FrameTransforms, frame_transforms),
    ("/demo/rig/rgbd/color", RawImage, color_image),
    ("/demo/rig/rgbd/depth", RawImage, depth_image),
    ("/demo/rig/rgbd/calibration", CameraCalibration, calibration),
    ("/demo/cloud/points", PointCloud, point_cloud),
    ("/demo/rig/joints", JointStates, joint_states),
]


def write(path: str, n: int, extra: bool) -> int:
    count = 0
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="dexflow make_foxglove_mcap.py")
        schema_ids: dict[str, int] = {}
        channels = []  # (channel id, build(i, t) -> bytes)
        for topic, cls, build in FOXGLOVE_CHANNELS:
            name = cls.DESCRIPTOR.full_name
            if name not in schema_ids:
                schema_ids[name] = w.register_schema(name=name, encoding="protobuf",
                                                     data=descriptor_set(cls.DESCRIPTOR.file))
            cid = w.register_channel(topic=topic, message_encoding="protobuf", schema_id=schema_ids[name])
            channels.append((cid, lambda i, t, b=build: b(i, t).SerializeToString()
                             + (extra_field() if extra and i == 0 else b"")))
        hb_cls, hb_file = heartbeat_class()
        hb_schema = w.register_schema(name="dexflow.DemoHeartbeat", encoding="protobuf",
                                      data=descriptor_set(hb_file))
        hb_cid = w.register_channel(topic="/demo/heartbeat", message_encoding="protobuf", schema_id=hb_schema)
        channels.append((hb_cid, lambda i, t: hb_cls(seq=i, node="demo", load=0.25 * i).SerializeToString()))
        js_cid = w.register_channel(topic="/demo/status", message_encoding="json", schema_id=0)
        channels.append((js_cid, lambda i, t: json.dumps({"seq": i, "state": "running"}).encode()))
        for i in range(n):
            t = T0_NS + i * PERIOD_NS
            for cid, build in channels:
                w.add_message(channel_id=cid, log_time=t, publish_time=t, sequence=i, data=build(i, t))
                count += 1
        w.finish()
    return count


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", metavar="OUT.mcap")
    ap.add_argument("--messages", type=int, default=3, help="messages per channel (default 3)")
    ap.add_argument("--no-extra-field", action="store_true",
                    help=f"do not append the unknown field {EXTRA_FIELD_NUMBER} to the first messages")
    args = ap.parse_args()
    if args.messages < 1:
        ap.error("--messages must be >= 1")
    count = write(args.out, args.messages, not args.no_extra_field)
    print(f"wrote {args.out}: {count} messages on {len(FOXGLOVE_CHANNELS) + 2} channels"
          f"{'' if args.no_extra_field else f', field {EXTRA_FIELD_NUMBER} on the first message of each Foxglove channel'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
