source: {plugin: scenario, duration: 1, people: []}
detector: simulated
robot: {plugin: log, output: café.jsonl}
