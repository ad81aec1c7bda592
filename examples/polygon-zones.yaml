# Polygon zones on the floor of the shared office footage (768x432, 10 fps): a trapezoid
# around the middle table stops the arm, a U-shaped (non-convex) approach zone around it
# slows it. Zones are fractions of the frame's width and height (units: relative), so they
# fit the footage at any resolution; docs/ZONES.md explains every setting.
#
#   fencekit validate examples/polygon-zones.yaml
#   fencekit run examples/polygon-zones.yaml --max-frames 400
#
# Paths are relative to the working directory (run from the repository root).
source: {plugin: video, path: ../shared/video/one-by-one-person-detection.mp4}
detector: {plugin: yolov8-onnx, model: ../shared/models/yolov8n_int8.onnx}
tracker: kalman            # inertia below needs track IDs: without a tracker it has no effect
zoner:
  plugin: polygons
  units: relative
  anchor: bottom-center    # the foot point: the natural rule for zones drawn on the floor
  zones:
    table:
      level: stop
      inertia: 5           # a tracked person still counts as here 5 frames (0.5 s) after leaving
      polygon: [[0.42, 0.64], [0.73, 0.64], [0.82, 1.0], [0.34, 1.0]]
    approach:
      level: slow
      polygon:
        - [0.25, 0.57]
        - [0.90, 0.57]
        - [0.98, 1.0]
        - [0.84, 1.0]
        - [0.75, 0.62]
        - [0.40, 0.62]
        - [0.32, 1.0]
        - [0.17, 1.0]
robot: {plugin: log, output: runs/commands.jsonl}
telemetry: {events: runs/events.jsonl, audit: runs/audit.jsonl}
