# The robot side of DexCap, as deployed on the workstation: a policy rollout. The chest camera's
# RGB-D becomes 1000-point clouds in the world frame at 20 Hz; the point-cloud diffusion policy
# (DexIL) turns the last 3 observation steps into a 20-step action chunk (wrist poses and LEAP
# joints for both arms); the 20 Hz controller follows it with jerk-limited motion and queries the
# policy again when a goal is reached or after h = 10 ticks (the paper's rule), holding the robot
# safely on stale or invalid input.
#
# This graph runs on simulated sensors (the rig's scene) and a simulated robot (two Frankas with
# LEAP hands), with the shipped small, untrained model: it shows the loop, its latencies and its
# safety, not a task. For a trained policy, point `policy.config.model` at a model directory made
# by tools/python/export_policy.py (operators/policy/MODEL_FORMAT.md); for the real robot,
# replace `robot` with the arms' and hands' drivers.
#   dexflow run graphs/dexcap_rollout.yaml --for 20s --summary
graph: dexcap-rollout
hosts: { workstation: {} }
nodes:
  rig:
    operator: capture.sim_rig
    rate_hz: 60
    config: { seed: 11, width: 640, height: 360, depth_every: 2 }
  down:
    operator: transform.resample
    rate_hz: 20
    inputs:
      chest: { from: rig/chest, deadline_ms: 100 }
      rgbd: { from: rig/rgbd, deadline_ms: 100 }
    config: { delay_ms: 40, max_gap_ms: 60, width: 640, height: 360 }
  cloud:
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
  robot:
    operator: robot.sim_bimanual
    rate_hz: 100
    inputs:
      command: control/command
    config: { seed: 3 }
  policy:
    operator: policy.diffusion
    inputs:
      state: robot/state
      request: control/request
      points: { from: cloud/points, trigger: false }
    config:
      model: operators/policy/models/small
      seed: 1
  control:
    operator: control.dexcap
    rate_hz: 20
    inputs:
      state: { from: robot/state, deadline_ms: 150 }
      actions: policy/actions
    config:
      requery: { h: 10 }
record:
  path: recordings/{graph}-{time}.mcap
  compression: lz4
  chunk_kib: 4096
