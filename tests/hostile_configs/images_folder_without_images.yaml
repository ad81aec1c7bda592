source: {plugin: images, path: media}
detector: simulated
