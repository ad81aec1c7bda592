source: {plugin: scenario, duration: 1, people: []}
detector: simulated
x-table:
  ? [a, b]
  : 1
