source: {plugin: scenario, duration: 1, people: []}
detector: simulated
telemetry: {events: !vault secret/path}
