source: {plugin: scenario, duration: 1, people: []}
safety:
  watchdog_s: 0.1
  max_frame_age_s: 0.2
  watchdog_s: 30
detector: simulated
