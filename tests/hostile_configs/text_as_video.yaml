source: {plugin: video, path: media/notes.txt}
detector: simulated
