source: {plugin: video, path: /dev/zero}
detector: simulated
