source: {plugin: scenario, duration: 1, people: []}
detector: simulated
x-when: 2024-13-45
