# Speed and separation monitoring (ISO/TS 15066 5.5.4) in simulation:
#   fencekit run examples/separation.yaml
# A camera 3 m up and 5 m behind the robot's base, pitched 30 degrees down (1280x720, f = 900 px),
# sees a visitor walk straight at the arm from 3.7 m to 0.5 m beyond its reach at 0.25 m/s,
# stand 5 s and walk away. The arm slows in steps as the visitor crosses S_p(v_max) = 2.15 m,
# and STOPs inside S_p at the lowest speed (1.98 m); every number is worked in docs/SSM.md.
# NOT a rated SSM function: see docs/SSM.md for what this is and is not.
source:
  plugin: scenario
  width: 1280
  height: 720
  fps: 30
  duration: 30
  people:
    - name: visitor
      size: [60, 160]          # the foot point is the box's bottom centre
      path: [[1.0, 640.0, 78.2], [1.8, 640.0, 83.9], [2.6, 640.0, 89.8], [3.4, 640.0, 95.9],
             [4.2, 640.0, 102.3], [5.0, 640.0, 108.9], [5.8, 640.0, 115.8], [6.6, 640.0, 122.9],
             [7.4, 640.0, 130.4], [8.2, 640.0, 138.1], [9.0, 640.0, 146.2], [9.8, 640.0, 154.7],
             [10.6, 640.0, 163.5], [11.4, 640.0, 172.7], [12.2, 640.0, 182.4],
             [13.0, 640.0, 192.5], [13.8, 640.0, 203.1], [18.8, 640.0, 203.1],
             [19.8, 640.0, 146.2], [20.8, 640.0, 108.9], [21.8, 640.0, 78.2]]
detector: {plugin: simulated, seed: 0}
zoner:
  plugin: separation
  # from: fencekit calibrate --pair 368,468.4,-1.5,-1 --pair 912,468.4,1.5,-1 \
  #                          --pair 818.5,252.7,1.5,2 --pair 461.5,252.7,-1.5,2
  calibration:
    pixels: [[368.0, 468.4], [912.0, 468.4], [818.5, 252.7], [461.5, 252.7]]
    floor_m: [[-1.5, -1.0], [1.5, -1.0], [1.5, 2.0], [-1.5, 2.0]]
  homography:
    - [0.006659267480577137, -3.8300442949515106e-19, -4.261931187569368]
    - [3.6069179664204464e-19, -0.012946002921597954, 4.856360598665161]
    - [3.1098684163169656e-19, 0.0019244058396969948, 0.30615547449724834]
  robot: {base_m: [0.0, 0.0], reach_m: 0.9}   # a UR16e: 900 mm reach
  v_max_m_s: 1.0           # the TCP's peak speed in a NORMAL move (d_normal = 5 s)
  stopping_time_s: 0.3     # T_s: measure it; the default 0.5 s is for an unknown arm
  # every other term at its default: v_human_m_s 1.6, reaction_time_s 0.2, intrusion_m 0.85,
  # position_uncertainty_m 0.1, foot_error_px 5, robot_uncertainty_m 0.05, min_speed 0.5,
  # speed_step 0.06, max_range_m 20, feet_cut_off stop
policy: {plugin: paper, t_buffer_s: 3.0, stop_release_s: 1.0}
optimizer: direct          # d = d_normal / speed, so the slowing shows undamped
robot: {plugin: sim}
motion: {d_normal: 5, d_slow: 10, d_min: 4, d_max: 11, d_initial: 5}
telemetry: {events: runs/separation/events.jsonl, events_every: change}
runtime: {capture_thread: false}
