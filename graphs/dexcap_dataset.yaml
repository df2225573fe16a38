# Dataset building: every 60 Hz frame of a human session retargeted onto the robot (LEAP fingertip
# IK and Franka arm IK, warm-started frame to frame) and recorded beside the human streams: the
# robot joint targets (`retarget/command`) and the remaining errors and flags (`retarget/status`).
#
# On its own the graph runs the simulated rig as the human:
#   dexflow run graphs/dexcap_dataset.yaml --for 10s --summary
# On a recorded session (e.g. one made with graphs/dexcap_capture.yaml), the recording stands in
# for `rig`, as fast as the IK goes:
#   dexflow replay recordings/dexcap-capture-<time>.mcap --graph graphs/dexcap_dataset.yaml \
#       --speed max --record recordings/dataset.mcap
# The human-to-robot mapping (`left` / `right`: fingertip scale and offset, the arms' bases) is
# documented in operators/src/retarget.rs; its defaults suit the rig's hand frames.
graph: dexcap-dataset
description: human hand motion retargeted frame by frame onto two LEAP hands and Franka arms
nodes:
  rig:
    operator: capture.sim_rig
    rate_hz: 60
    # The IK needs no images: a small frame keeps the standalone run light.
    config: { seed: 7, width: 320, height: 180, depth_every: 2 }
  retarget:
    operator: retarget.dexcap
    # One solve per frame: the rig publishes the right glove last.
    inputs:
      right_hand: { from: rig/right_hand, deadline_ms: 100 }
      left_hand: { from: rig/left_hand, trigger: false }
      left_wrist: { from: rig/left_wrist, trigger: false }
      right_wrist: { from: rig/right_wrist, trigger: false }
record:
  path: recordings/{graph}-{time}.mcap
  compression: lz4
