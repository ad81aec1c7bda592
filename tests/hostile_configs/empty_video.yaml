source: {plugin: video, path: media/empty.mp4}
detector: simulated
