# Two cameras on one cell, replayed from the shared footage 30 s apart (a stand-in for two
# views of the same room): each camera runs its own detector, tracker and zoner on its own
# worker; the strictest camera decides, and a fault on either is a fault.
#
#   fencekit validate examples/two-cameras.yaml
#   fencekit run examples/two-cameras.yaml --max-frames 100
#
# On 2 cores give each camera's detector one thread (two detectors share the CPU).
# Paths are relative to the working directory (run from the repository root).
cameras:
  door:
    source: {plugin: video, path: ../shared/video/one-by-one-person-detection.mp4}
  bench:
    source: {plugin: video, path: ../shared/video/one-by-one-person-detection.mp4, start_s: 30}
    zoner: {plugin: whole-frame, level: slow}   # anyone seen from the bench camera: SLOW
detector: {plugin: yolov8-onnx, model: ../shared/models/yolov8n_f32.onnx, intra_op_threads: 1}
tracker: kalman
robot: {plugin: log, output: runs/commands.jsonl}
telemetry: {events: runs/events.jsonl, audit: runs/audit.jsonl}
