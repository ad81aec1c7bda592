source: {plugin: scenario, path: alias_bomb.yaml}
detector: simulated
