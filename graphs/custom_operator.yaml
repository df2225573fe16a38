# An operator from its own crate (operators/external_example), named by its executable.
# `exe:` without a slash is looked up next to the `dexflow` binary, then on PATH.
# Build and run:
#   cargo build -p dexflow-example-operator
#   dexflow run graphs/custom_operator.yaml --for 5s --summary
graph: custom-operator
nodes:
  wrist:
    operator: diag.pose_source
    rate_hz: 60
    config: { radius_m: 0.2, child_frame_id: right_wrist }
  scale:
    exe: dexflow-example-scale-pose
    inputs: { pose: wrist/pose }
    config: { scale: 2.0 }
  sink:
    operator: diag.pose_sink
    inputs: { pose: scale/pose }
