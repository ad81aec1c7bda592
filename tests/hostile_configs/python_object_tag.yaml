source: {plugin: scenario, duration: 1, people: []}
detector: simulated
robot: !!python/object/apply:os.system ['echo pwned']
