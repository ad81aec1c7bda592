source: {plugin: video, path: media/tiny.avi, fps: .inf}
detector: simulated
