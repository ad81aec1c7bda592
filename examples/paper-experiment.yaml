# The paper's experiment (Table I) in simulation: `fencekit experiment examples/paper-experiment.yaml`
# Three methods, each a set of overrides of `base`; six cycles A -> B -> A (ideal 60 s).
# Needs no model, camera or robot: the scenario gives ground truth, the simulated detector
# turns it into detections, the sim arm executes the commands. See docs/EXPERIMENT.md.
name: paper
scenario: scenarios/paper.yaml   # relative to this file
cycles: 6
reaction_budget_s: 0.5           # CAR: the arm must stand still this soon after a critical entry
truth_zoner: vertical-three      # the physical zones, for ground truth (whatever a method uses)

base:                            # an ordinary pipeline config, minus `source`
  detector: {plugin: simulated, seed: 0}   # ideal: no misses, no false boxes, no jitter, no delay
  zoner: {plugin: vertical-three, rule: overlap}
  policy: {plugin: paper, t_buffer_s: 3.0, stop_release_s: 1.0}
  optimizer: {plugin: cvxpy-osqp, alpha: 1.0, beta: 0.85}
  robot: {plugin: sim}
  motion: {d_normal: 5, d_slow: 10, d_min: 4, d_max: 11, d_initial: 5, d_prev_update: per_move}
  telemetry: {summary: false}
  runtime: {capture_thread: false}         # scenario frames cost nothing to make: no thread

methods:
  - id: immediate-stop
    name: Immediate stop
    paper: {oe: 61.8, sl_ms: 31.4, car: 98}
    zoner: {plugin: whole-frame, level: stop}   # anyone anywhere in the frame => STOP
    policy: {stop_release_s: 3.0}               # move again (at normal speed) after 3 s clear
  - id: zone
    name: Zone-based
    paper: {oe: 66.7, sl_ms: 32.7, car: 98}
    optimizer: direct                           # d jumps to d_des: no smoothing
  - id: zone-qp
    name: Zone-based + QP
    paper: {oe: 64.5, sl_ms: 33.2, car: 98}
    optimizer: cvxpy-osqp                       # the duration QP (the paper's SQP)

pairs:                           # figures like the paper's "with and without SQP"
  - [zone, zone-qp]

monte_carlo:                     # --runs N --seed S
  duration_s: 120
  people: [1, 3]
  stops: [1, 3]
  dwell_s: [1.0, 8.0]
  speed_px_s: [200, 500]
  miss_rate: [0.0, 0.10]

sweep:                           # --sweep-miss
  miss_rates: [0.0, 0.05, 0.1, 0.2, 0.3]
  stop_release_s: [0.0, 1.0]
  methods: [zone-qp]
  runs: 4
