source: {plugin: scenario, duration: 1, people: []}
detector: simulated
safety: {!!python/name:os.system watchdog_s: 1}
