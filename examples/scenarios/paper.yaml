# The paper's scene (Sec. IV-C): after the robot completes its first cycle (10 s) a person
# stands 10 s in an attention zone, 10 s in the critical zone, 10 s in an attention zone, then
# leaves. Frame 1280x720 (the paper's display), 30 fps. Zones (vertical-three, overlap rule):
# attention [0, 320), critical [320, 960], attention (960, 1280].
#
# The person walks at 400 px/s. Their box (160 x 440) reaches the critical band
# (right edge x2 = 320) at exactly t = 20.5 and leaves it at t = 30.5, so the ground truth is:
#   10.5 - 20.5  attention (left)    20.5 - 30.5  critical    30.5 - 40.5  attention (left)
# The entry is 0.5 s after the nominal cycle end so that it does not coincide with a leg
# boundary (see docs/EXPERIMENT.md).
width: 1280
height: 720
fps: 30
duration: 240          # long enough for every method to finish its six cycles
people:
  - name: worker
    size: [160, 440]     # box width, height (px)
    path:                # [t (s), box-centre x (px), box-centre y (px)]
      - [10.5, -80, 420]   # just outside the left edge: walks in
      - [11.1, 160, 420]   # stands in the left attention zone
      - [20.3, 160, 420]
      - [20.5, 240, 420]   # right edge touches x = 320: critical from here
      - [21.5, 640, 420]   # stands in the middle of the critical zone
      - [29.5, 640, 420]
      - [30.5, 240, 420]   # right edge back at 320: critical until here
      - [30.7, 160, 420]   # stands in the left attention zone again
      - [39.9, 160, 420]
      - [40.5, -80, 420]   # gone through the left edge
