graph: two-hosts
hosts:
  workstation: {}
  nuc: { description: the robot computer }
nodes:
  counter: { operator: source.counter, host: workstation, rate_hz: 50 }
  log:
    operator: sink.log
    host: workstation
    spin: true
    inputs: { value: counter/count }
  # The nuc's own counter: `test.Count.v1` cannot cross hosts (not a dexflow type).
  tally: { operator: source.counter, host: nuc, rate_hz: 50 }
  # merge and echo feed each other; the loop is broken by a non-triggering input.
  merge:
    operator: merge.add
    host: nuc
    inputs:
      a: tally/count
      b: { from: echo/y, trigger: false }
  echo:
    operator: transform.scale
    host: nuc
    inputs: { x: merge/sum }
    config: &scale { factor: 2 }
  double:
    operator: transform.scale
    host: nuc
    inputs: { x: tally/count }
    config: *scale
