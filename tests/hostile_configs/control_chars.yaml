source: {plugin: scenario, duration: 1, people: []}
detector: simulated
telemetry: {events: "a[31mb"}
