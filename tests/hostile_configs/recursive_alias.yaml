source: {plugin: scenario, duration: 1, people: []}
detector: simulated
zoner: &loop {plugin: vertical-three, rule: [*loop]}
