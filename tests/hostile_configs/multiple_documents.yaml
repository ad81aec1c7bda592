source: {plugin: scenario, duration: 1, people: []}
detector: simulated
---
safety: {watchdog_s: 30}
