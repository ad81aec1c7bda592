# The productivity frontier: how much OE a fence can keep at CAR 100 % with no reaction budget.
#   fencekit experiment examples/frontier.yaml --frontier --out runs/frontier
# writes the table into docs/EXPERIMENT.md (between the frontier markers) and the figure to
# docs/figures/frontier.png. Every point = a method below x one choice per `frontier.axes`
# entry, run on the paper's scene, `frontier.runs` Monte-Carlo scenes and the sweep's walks,
# all with reaction_budget_s 0 (the arm at rest when the box reaches the critical zone).
#
# The floor. The paper's scene and the Monte-Carlo scenes are read at 250 px per metre (the
# paper's 440 px person is 1.76 m tall and walks 400 px/s = 1.6 m/s, ISO 13855's speed); the
# sweep's walks at 320 px/m, as examples/prediction-sweep.yaml. `scene_overrides` gives each
# scene its calibration: the approach zoner's px_per_m, the separation zoner's homography
# (a frontal floor: x = (u - 640) / scale, y = (640 - v) / scale, the feet on y = 0; the
# robot's base under the frame centre, its reach to the critical band's edge for a 160 px box).
name: frontier
scenario: scenarios/paper.yaml
cycles: 6
reaction_budget_s: 0.0           # the file's own table is judged the same way as the frontier
truth_zoner: vertical-three

base:
  detector: {plugin: simulated, seed: 0}
  zoner: {plugin: vertical-three, rule: overlap}
  policy: {plugin: paper, t_buffer_s: 3.0, stop_release_s: 1.0}
  optimizer: {plugin: cvxpy-osqp, alpha: 1.0, beta: 0.85}
  robot: {plugin: sim}
  motion: {d_normal: 5, d_slow: 10, d_min: 4, d_max: 11, d_initial: 5, d_prev_update: per_move}
  telemetry: {summary: false}
  runtime: {capture_thread: false}

methods:
  - id: immediate-stop
    name: Immediate stop
    zoner: {plugin: whole-frame, level: stop}
    policy: {stop_release_s: 3.0}
  - id: zone
    name: Zone-based
    optimizer: direct
  - id: zone-qp
    name: Zone-based + QP
    optimizer: cvxpy-osqp
  - id: separation
    name: Separation (ISO/TS 15066)
    optimizer: direct
    zoner:
      plugin: separation
      calibration:
        pixels: [[0, 640], [1280, 640], [1280, 400], [0, 400]]
        floor_m: [[-2.56, 0.0], [2.56, 0.0], [2.56, 0.96], [-2.56, 0.96]]
      robot: {base_m: [0.0, 0.0], reach_m: 1.6}
      v_max_m_s: 1.0
      stopping_time_s: 0.1964
      reaction_time_s: 0.0373      # 1 frame at 30 fps + 4 ms (command delay, a tick)
      intrusion_m: 0.0             # the reach already ends at the box's edge
  - id: graded
    name: Graded (approach + graded policy)
    # examples/graded.yaml is this method as a plain `fencekit run` config
    zoner: {plugin: approach, px_per_m: 250, v_human_m_s: 2.0, reaction_time_s: 0.0373,
            stopping_time_s: 0.1964, speed_step: 0}
    # held boxes for missed frames; horizon 0: a lost person's box moves on by their
    # velocity over the time unseen, nothing more (the zoner covers the time to stop)
    tracker: {plugin: kalman, iou_min: 0.1, max_age_s: 1.0, predict: true, horizon_s: 0.0,
              max_speed_px_s: 1500}
    policy: {plugin: graded, stopping_time_s: 0.1964, blend_s: 1.0, settle_s: 0.1,
             speed_step: 0}
    optimizer: direct
    motion: {d_slow: 5, d_prev_update: per_frame}

frontier:
  axes:
    arm:                         # how a new d reaches the arm (docs/UR.md, "The two control modes")
      movej: {robot: {reissue: full}}      # re-issue: every move takes d from where the arm is
      slider: {robot: {reissue: scaled}}   # speed slider: d is the leg's duration at that speed
    tracker:
      as-method: {}              # the zone methods: none; graded: its own (held boxes, horizon 0)
      predict: {tracker: {plugin: kalman, iou_min: 0.1, max_age_s: 1.0, predict: true,
                          horizon_s: 0.25, max_speed_px_s: 1500}}
  runs: 4                        # Monte-Carlo scenes per point (monte_carlo: below)
  seed: 1
  sweep:
    speeds_m_s: [1.0, 2.0]
    px_per_m: 320
    latencies_ms: [0, 100, 300]
    miss_rates: [0.0, 0.1]
    runs: 1
    cycles: 2
  scene_overrides:
    sweep:
      graded: {zoner: {px_per_m: 320}}
      separation:
        zoner:
          calibration:
            pixels: [[0, 640], [1280, 640], [1280, 400], [0, 400]]
            floor_m: [[-2.0, 0.0], [2.0, 0.0], [2.0, 0.75], [-2.0, 0.75]]
          robot: {base_m: [0.0, 0.0], reach_m: 1.25}
  docs: ../docs/EXPERIMENT.md
  figure: ../docs/figures/frontier.png

monte_carlo:
  duration_s: 120
  people: [1, 3]
  stops: [1, 3]
  dwell_s: [1.0, 8.0]
  speed_px_s: [200, 500]
  miss_rate: [0.0, 0.10]
