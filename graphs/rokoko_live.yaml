# Rokoko Smartgloves, live from Rokoko Studio.
#
# In Studio: Settings > Streaming > Custom connection, JSON (version 3), to this machine's address
# and port 14551 (the port DexCap listened on), at 60 fps.
#
# The receiver publishes `gloves/left_hand` and `gloves/right_hand` (dexflow.HandJoints.v1: the 21
# joints per hand, wrist first, then thumb .. little finger, proximal .. tip), converted from
# Unity's left-handed Y-up frame to the runtime's right-handed x forward, y left, z up, in frame
# `world` (the Studio scene). The capture stamp is this machine's CLOCK_MONOTONIC at receipt.
# A hand goes out only when a new frame of it arrives, so consumers that give their input a
# `deadline_ms` see a stopped stream as a miss. Bad datagrams (malformed, truncated, oversized,
# no gloves, missing joints, NaN) are counted per reason in `dexflow top` and skipped.
#
# The bind address is loopback: Studio on the same machine. For a Studio on another machine use
# `bind: "0.0.0.0:14551"` (the operator's default). With no Studio running the node just
# publishes nothing.
#
# Run it:    dexflow run graphs/rokoko_live.yaml --for 10s --summary
# Watch it:  dexflow top   (rejections per reason)   /   dexflow hz gloves/left_hand
graph: rokoko-live
description: Rokoko Studio glove stream (JSON over UDP) as HandJoints
nodes:
  gloves:
    operator: capture.rokoko_udp
    rate_hz: 60
    config:
      bind: "127.0.0.1:14551"
      # actor: Actor1        # absent: the first actor with gloves
      max_packet_bytes: 65507
      frame_id: world
