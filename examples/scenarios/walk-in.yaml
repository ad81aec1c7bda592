# One person walks straight in from the left edge at 1.6 m/s (ISO 13855's walking speed), into
# the critical zone, stands 2 s at the frame centre and walks on out through the right edge.
# The scene of examples/prediction-sweep.yaml at one speed; `--sweep-prediction` builds the same
# walk for every speed in `sweep.speeds_m_s` (tools/experiment/prediction.py, walk_people).
#
# Scale: 320 px per metre on the walking line (the 1280 px frame ~ 4 m of floor), so
# 1.6 m/s = 512 px/s. Frame 1280x720 at 60 fps. A simulated detector latency is the scenario
# source's `latency_s` (the sweep sets it per cell), so it is part of every frame's age.
# Zones (vertical-three, overlap rule): critical [320, 960]. The 160 x 440 box:
#   2.375      right edge at x = 0: visible from here, D = 320 px (1 m) before the critical zone
#   3.0        right edge at x = 320: critical (D / v = 0.625 s after it became visible)
#   3.78125    box centre at 640, stands until 5.78125
#   7.1875     gone through the right edge (critical until its left edge passes 960 at 6.875)
width: 1280
height: 720
fps: 60
duration: 90
people:
  - name: walker
    size: [160, 440]
    path:                # [t (s), box-centre x (px), box-centre y (px)]
      - [2.375, -80, 420]
      - [3.78125, 640, 420]
      - [5.78125, 640, 420]
      - [7.1875, 1360, 420]
