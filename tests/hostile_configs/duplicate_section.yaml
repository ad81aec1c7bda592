source: {plugin: scenario, duration: 1, people: []}
detector: simulated
robot: {plugin: log, output: a.jsonl}
robot: {plugin: log, output: b.jsonl}
