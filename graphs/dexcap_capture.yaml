# The human side of DexCap, as deployed on the NUC: capture at 60 Hz (chest and wrist poses, two
# 21-joint gloves, 1280x720 RGB-D with depth at 30 fps), resampled by timestamp onto the robot's
# 20 Hz grid, and turned into 1000-point clouds in the world frame for the policy; the hands and
# wrists are retargeted live onto the robot (two LEAP hands, two Franka arms) at the same 20 Hz.
#
# This graph runs on the simulated rig, so it needs no hardware. For the real rig, replace `rig`
# with `capture.rokoko_udp` (gloves) and the T265 / L515 drivers. To replay a DexCap recording,
# use `capture.dexcap_recording` (see graphs/dexcap_replay_folder.yaml).
#   dexflow run graphs/dexcap_capture.yaml --for 10s --summary
# Every stream is recorded to recordings/dexcap-capture-<UTC time>.mcap (see `record:` below);
# `dexflow mcap info FILE` describes a recording, and Foxglove or Rerun open it as it is.
graph: dexcap-capture
hosts: { nuc: {} }
nodes:
  rig:
    operator: capture.sim_rig
    rate_hz: 60
    config: { seed: 7, width: 1280, height: 720, depth_every: 2 }
  down:
    operator: transform.resample
    rate_hz: 20
    inputs:
      chest: { from: rig/chest, deadline_ms: 100 }
      left_wrist: rig/left_wrist
      right_wrist: rig/right_wrist
      left_hand: rig/left_hand
      right_hand: rig/right_hand
      rgbd: { from: rig/rgbd, deadline_ms: 100 }
    # Look back past one 60 Hz period plus the rig's render latency, so poses are interpolated.
    config: { delay_ms: 40, max_gap_ms: 60, width: 1280, height: 720 }
  cloud:
    operator: transform.pointcloud
    inputs:
      rgbd: { from: down/rgbd, deadline_ms: 200 }
      chest: { from: down/chest, trigger: false }
    config:
      points: 1000
      max_depth_m: 1.0
      # The simulated table, 0.55 m below the chest, in the world frame (the chest T265's pose at
      # start, pitched 40 degrees down): normal (0, cos 40, sin 40).
      table_plane: [0.0, 0.766044, 0.642788, 0.55]
      width: 1280
      height: 720
  retarget:
    operator: retarget.dexcap
    # One solve per 20 Hz grid time: the resampler publishes the right hand last.
    inputs:
      right_hand: { from: down/right_hand, deadline_ms: 200 }
      left_hand: { from: down/left_hand, trigger: false }
      left_wrist: { from: down/left_wrist, trigger: false }
      right_wrist: { from: down/right_wrist, trigger: false }
record:
  path: recordings/{graph}-{time}.mcap
  # RGB-D at 60 Hz is ~220 MB/s raw; lz4 keeps up on one core where zstd does not.
  compression: lz4
  chunk_kib: 4096
