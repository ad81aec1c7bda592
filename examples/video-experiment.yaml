# The three methods on recorded footage with the real detector (YOLOv8n on onnxruntime) and
# the simulated arm: `fencekit experiment examples/video-experiment.yaml` from the repository
# root (the paths below are relative to the working directory, as in `fencekit run`).
#
# There is no ground truth in a video, so the metrics that need it (CAR, system latency from a
# true zone entry) are reported as n/a; OE, stops, slow phases, smoothness and the per-frame
# compute time are measured. The footage is 139 s at 10 fps; on 2 CPU cores the detector takes
# ~75-80 ms a frame, so each method takes about two minutes (add --time-limit 20 for a taste).
name: video
source: {plugin: video, path: ../shared/video/one-by-one-person-detection.mp4}
cycles: 6

base:
  detector: {plugin: yolov8-onnx, model: ../shared/models/yolov8n_int8.onnx}
  zoner: {plugin: vertical-three, rule: overlap}
  policy: {plugin: paper, t_buffer_s: 3.0, stop_release_s: 1.0}
  optimizer: cvxpy-osqp
  robot: {plugin: sim}
  telemetry: {summary: false}

methods:
  - id: immediate-stop
    name: Immediate stop
    paper: {oe: 61.8, sl_ms: 31.4, car: 98}
    zoner: {plugin: whole-frame, level: stop}
    policy: {stop_release_s: 3.0}
  - id: zone
    name: Zone-based
    paper: {oe: 66.7, sl_ms: 32.7, car: 98}
    optimizer: direct
  - id: zone-qp
    name: Zone-based + QP
    paper: {oe: 64.5, sl_ms: 33.2, car: 98}
    optimizer: cvxpy-osqp

pairs:
  - [zone, zone-qp]
