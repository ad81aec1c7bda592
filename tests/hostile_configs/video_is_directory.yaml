source: {plugin: video, path: media}
detector: simulated
