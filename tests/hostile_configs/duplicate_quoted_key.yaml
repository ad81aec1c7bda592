source: {plugin: scenario, duration: 1, people: []}
detector: {plugin: simulated, score: 0.5, 'score': 0.9}
