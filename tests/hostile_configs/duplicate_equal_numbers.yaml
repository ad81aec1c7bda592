source: {plugin: scenario, duration: 1, people: []}
detector: simulated
x-table: {1: a, 1.0: b}
