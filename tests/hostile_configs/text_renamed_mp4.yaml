source: {plugin: video, path: media/not_a_video.mp4}
detector: simulated
