source: {plugin: images, path: media/*.png}
detector: simulated
