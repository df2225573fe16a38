# A three-process pose pipeline: a 100 Hz source, a relay woken by iceoryx2 events, and a sink
# that checks sequence continuity and measures end-to-end latency from the origin stamps.
# Run it:  dexflow run graphs/pose_pipeline.yaml --for 5s --summary
graph: pose-pipeline
description: wiring and latency check with diagnostic operators
nodes:
  source:
    operator: diag.pose_source
    rate_hz: 100
    config: { radius_m: 0.2, revolutions_hz: 0.5 }
  relay:
    operator: diag.pose_relay
    inputs: { pose: source/pose }
    deadline_ms: 50
    config: { offset_m: [0.0, 0.0, 0.1] }
  sink:
    operator: diag.pose_sink
    inputs:
      pose: { from: relay/pose, deadline_ms: 50 }
    config: { report_s: 1.0 }
