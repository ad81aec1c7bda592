source: {plugin: scenario, duration: 1, people: []}
detector: simulated
x-deep: &d [[[[[[[[[[[[[[[[[[[[]]]]]]]]]]]]]]]]]]]]
zoner: [[[[[[[[[[[[[[[[[[[[*d]]]]]]]]]]]]]]]]]]]]
