# A small valid pipeline: counter -> scale -> log, with a side input that does not trigger.
graph: test-pipeline
description: counter -> scale -> log
nodes:
  counter:
    operator: source.counter
    rate_hz: 100
    config: { start: 1, step: 2 }
  scale:
    operator: transform.scale
    inputs:
      x: counter/count
    config:
      factor: 0.5
      clamp: { min: -1, max: 1.5e0 }
  log:
    operator: sink.log
    deadline_ms: 50
    on_miss: hold
    inputs:
      value: { from: scale/y, deadline_ms: 20, queue: 4 }
      extra: { from: counter/pose, trigger: false }
    rt: { priority: 10, cpu: 0, lock_memory: false }
    restart: { policy: always, max_restarts: 3 }
    ready_timeout_s: 2.5
    config:
      prefix: 'log: '
      levels:
        - { name: low, threshold: 0.1 }
        - name: high
          threshold: 0.9
