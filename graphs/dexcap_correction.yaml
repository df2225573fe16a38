# DexCap's human-in-the-loop correction: the policy rolls out on the robot while the human, wearing
# the capture rig, corrects it live (paper, "Human-in-the-loop correction"). In residual mode the
# human's wrist and finger changes since the start of the rollout are added to the policy's
# actions (alpha on the wrists, beta on the fingers; beta < 0.1 works best); a foot pedal toggles
# teleoperation, where the robot follows the human's wrist change and fingertips (through the
# retargeting IK) directly, and back. Every corrected step is marked on `correction/events`, so
# the recording splits into the original data and the correction dataset.
#
# On the simulated rig and robot, the pedal is scripted (teleoperation from 4 s to 8 s). For a
# USB foot pedal or a keyboard, give `pedal` a `device:` (e.g. /dev/input/by-id/...-event-kbd)
# instead of `script:`.
#
# Deployed, the human side (rig, down, retarget, pedal) runs on the NUC and the rest on the
# workstation; the four streams between them (the chest camera's RGB-D frames and pose, the
# retargeted human, the pedal) cross through each host's Zenoh bridge. The controller watches the
# human's stream (`human`): if the link drops, the robot holds within 200 ms, and goes on when the
# stream returns.
#   dexflow run graphs/dexcap_correction.yaml --for 12s --summary          (all on this machine)
#   dexflow run graphs/dexcap_correction.yaml --host nuc                   (on the NUC)
#   dexflow run graphs/dexcap_correction.yaml --host workstation           (on the workstation)
# The bridges find each other by multicast discovery on the LAN. With fixed addresses, give the
# NUC `bridge: { listen: [tcp/0.0.0.0:7447] }` and the workstation
# `bridge: { connect: [tcp/<the NUC's address>:7447] }`, or pass `--listen` / `--connect`.
graph: dexcap-correction
hosts:
  nuc: { description: "the human's mini-PC (DexCap's backpack NUC): capture rig and glove" }
  workstation: { description: "the robot's workstation: policy, correction, controller" }
nodes:
  rig:
    host: nuc
    operator: capture.sim_rig
    rate_hz: 60
    config: { seed: 7, width: 640, height: 360, depth_every: 2 }
  down:
    host: nuc
    operator: transform.resample
    rate_hz: 20
    inputs:
      chest: { from: rig/chest, deadline_ms: 100 }
      left_wrist: rig/left_wrist
      right_wrist: rig/right_wrist
      left_hand: rig/left_hand
      right_hand: rig/right_hand
      rgbd: { from: rig/rgbd, deadline_ms: 100 }
    config: { delay_ms: 40, max_gap_ms: 60, width: 640, height: 360 }
  cloud:
    host: workstation
    operator: transform.pointcloud
    inputs:
      rgbd: { from: down/rgbd, deadline_ms: 200 }
      chest: { from: down/chest, trigger: false }
    config:
      points: 1000
      max_depth_m: 1.0
      table_plane: [0.0, 0.766044, 0.642788, 0.55]
      width: 640
      height: 360
  retarget:
    host: nuc
    operator: retarget.dexcap
    inputs:
      right_hand: { from: down/right_hand, deadline_ms: 200 }
      left_hand: { from: down/left_hand, trigger: false }
      left_wrist: { from: down/left_wrist, trigger: false }
      right_wrist: { from: down/right_wrist, trigger: false }
  pedal:
    host: nuc
    operator: source.pedal
    rate_hz: 100
    config: { script: [4.0, 8.0] }
  robot:
    host: workstation
    operator: robot.sim_bimanual
    rate_hz: 100
    inputs:
      command: control/command
    config: { seed: 3 }
  policy:
    host: workstation
    operator: policy.diffusion
    inputs:
      state: robot/state
      request: control/request
      points: { from: cloud/points, trigger: false }
    config:
      model: operators/policy/models/small
      seed: 1
  correction:
    host: workstation
    operator: control.correction
    inputs:
      actions: policy/actions
      human: { from: retarget/command, deadline_ms: 200 }
      state: { from: robot/state, trigger: false }
      pedal: pedal/pedal
    config: { alpha: 1.0, beta: 0.05 }
  control:
    host: workstation
    operator: control.dexcap
    rate_hz: 20
    inputs:
      state: { from: robot/state, deadline_ms: 150 }
      actions: correction/actions
      human: { from: retarget/command, deadline_ms: 200, trigger: false }
    config:
      requery: { h: 10 }
record:
  path: recordings/{graph}-{time}.mcap
  compression: lz4
  chunk_kib: 4096
