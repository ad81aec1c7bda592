source: {plugin: scenario, duration: 1, people: []}
detector: simulated
faults:
  inject:
    - stage: detector
      kind: raise
      at_frame: 3
      kind: nan
