graph: two-hosts
hosts:
  workstation: {}
  nuc: { description: the robot computer }
nodes:
  counter: { operator: source.counter, host: workstation, rate_hz: 50 }
  # merge and echo feed each other; the loop is broken by a non-triggering input.
  merge:
    operator: merge.add
    host: nuc
    inputs:
      a: counter/count
      b: { from: echo/y, trigger: false }
  echo:
    operator: transform.scale
    host: nuc
    inputs: { x: merge/sum }
    config: &scale { factor: 2 }
  double:
    operator: transform.scale
    host: nuc
    inputs: { x: counter/count }
    config: *scale
  log:
    operator: sink.log
    host: workstation
    spin: true
    inputs: { value: echo/y }
