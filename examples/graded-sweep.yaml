# What graded slowing's gain depends on: the detector's misses and latency, walking speeds.
#   fencekit experiment examples/graded-sweep.yaml --sweep-prediction   # speed x latency x misses
#   fencekit experiment examples/graded-sweep.yaml --sweep-miss --runs 8  # CAR vs miss rate
# The walk of examples/prediction-sweep.yaml (320 px per metre, 60 fps), reaction_budget_s 0;
# `graded` as in examples/graded.yaml at this scene's scale, beside `prediction` (the kalman
# tracker's swept box with the paper's zones, issue #13). The sweep sets the approach zoner's
# reaction_time_s per cell (one frame + the detector's latency + 4 ms; the 0.0373 below is for
# the 30 fps Monte-Carlo scenes) and the predicting tracker's horizon (that + the stop); graded
# keeps its horizon 0 (its zoner covers the stop).
name: graded-sweep
scenario: scenarios/walk-in.yaml
cycles: 2
reaction_budget_s: 0.0
truth_zoner: vertical-three

base:
  detector: {plugin: simulated, seed: 0}
  zoner: {plugin: vertical-three, rule: overlap}
  policy: {plugin: paper, t_buffer_s: 3.0, stop_release_s: 1.0}
  optimizer: {plugin: cvxpy-osqp, alpha: 1.0, beta: 0.85}
  robot: {plugin: sim, reissue: scaled}
  motion: {d_normal: 5, d_slow: 10, d_min: 4, d_max: 11, d_initial: 5, d_prev_update: per_move}
  telemetry: {summary: false}
  runtime: {capture_thread: false}

methods:
  - id: prediction
    name: zone+QP + prediction
    tracker: {plugin: kalman, iou_min: 0.1, max_age_s: 1.0, predict: true, horizon_s: 0.234,
              max_speed_px_s: 1500}
  - id: graded
    name: Graded
    zoner: {plugin: approach, px_per_m: 320, v_human_m_s: 2.0, reaction_time_s: 0.0373,
            stopping_time_s: 0.1964, speed_step: 0}
    tracker: {plugin: kalman, iou_min: 0.1, max_age_s: 1.0, predict: true, horizon_s: 0.0,
              max_speed_px_s: 1500}
    policy: {plugin: graded, stopping_time_s: 0.1964, blend_s: 1.0, settle_s: 0.1,
             speed_step: 0}
    optimizer: direct
    motion: {d_slow: 5, d_prev_update: per_frame}

monte_carlo:                       # --sweep-miss: the random scenes (1280x720, 30 fps)
  duration_s: 120
  people: [1, 3]
  stops: [1, 3]
  dwell_s: [1.0, 8.0]
  speed_px_s: [200, 500]
  miss_rate: [0.0, 0.10]

sweep:
  methods: [prediction, graded]
  miss_rates: [0.0, 0.1, 0.2, 0.3]
  stop_release_s: [0.0]            # --sweep-miss: no STOP hold (graded holds nothing anyway)
  runs: 2
  speeds_m_s: [1.0, 1.6, 2.0]
  px_per_m: 320
  latencies_ms: [0, 100, 200, 300]
  walk: {width: 1280, height: 720, fps: 60, size: [160, 440], y: 420, entry_s: 3.0, dwell_s: 2.0,
         near_miss_px: 100}
  horizon: needed
  horizon_margin_frames: 1
