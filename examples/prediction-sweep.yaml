# Tracking and prediction (issue #13): `fencekit experiment examples/prediction-sweep.yaml`
# runs the three methods on one walk (1.6 m/s, ideal detector); add `--sweep-prediction` for
# CAR and OE per walking speed x simulated detector latency x miss rate, with the physical
# bound per cell (docs/EXPERIMENT.md, "Tracking and prediction").
name: prediction
scenario: scenarios/walk-in.yaml   # one person walking in at 1.6 m/s (the sweep builds the others)
cycles: 2                          # ideal 20 s; the run also waits for the person to leave
reaction_budget_s: 0.0             # CAR: the arm at rest before the box reaches the critical zone
truth_zoner: vertical-three

base:
  detector: {plugin: simulated, seed: 0}
  zoner: {plugin: vertical-three, rule: overlap}
  policy: {plugin: paper, t_buffer_s: 3.0, stop_release_s: 1.0}
  optimizer: {plugin: cvxpy-osqp, alpha: 1.0, beta: 0.85}
  # stop_decel 2 rad/s^2; a d_normal leg cruises at 0.393 rad/s => 0.196 s to stop.
  # reissue: scaled (d as a speed): with the contract's full re-issue, one scene's OE depends on
  # where in a leg the last re-issue lands, which hides the time a stop costs (EXPERIMENT.md).
  robot: {plugin: sim, reissue: scaled}
  motion: {d_normal: 5, d_slow: 10, d_min: 4, d_max: 11, d_initial: 5, d_prev_update: per_move}
  telemetry: {summary: false}
  runtime: {capture_thread: false}

methods:
  - id: zone-qp
    name: Zone-based + QP
    optimizer: cvxpy-osqp
  - id: tracking
    name: + tracking
    tracker: {plugin: kalman, iou_min: 0.1, max_age_s: 1.0, predict: false}
  - id: prediction
    name: + prediction
    # horizon_s auto: the measured sensor-to-command latency (the frame's age: the scenario's
    # latency_s + this machine's compute) + stopping_time_s, what follows it: 1 frame (sampling)
    # + 4 ms (command delay, a tick) + 0.196 s stop + 1 frame of margin (as sweep.horizon: auto).
    tracker: {plugin: kalman, iou_min: 0.1, max_age_s: 1.0, predict: true, horizon_s: auto,
              stopping_time_s: 0.234, max_speed_px_s: 1500}

sweep:                             # --sweep-prediction (miss_rates, methods, runs shared with --sweep-miss)
  methods: [zone-qp, tracking, prediction]
  speeds_m_s: [0.5, 1.0, 1.6, 2.0]
  px_per_m: 320                    # the 1280 px frame ~ 4 m of floor on the walking line
  latencies_ms: [0, 50, 100, 200, 300]   # the scenario's latency_s: in every frame's age
  miss_rates: [0.0, 0.1, 0.2]
  runs: 3                          # detector seeds per cell with misses (one at miss rate 0)
  stop_release_s: [1.0]
  walk: {width: 1280, height: 720, fps: 60, size: [160, 440], y: 420, entry_s: 3.0, dwell_s: 2.0,
         near_miss_px: 100}        # + a near miss per speed and latency: stops 100 px short
  horizon: auto                    # horizon_s auto (measured latency) + stopping_time_s = frame +
                                   # arm delay + stop time + margin; `needed`: the bound, per cell
  horizon_margin_frames: 1
