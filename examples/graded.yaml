# Graded slowing on the paper's scene, as a plain pipeline config:
#   fencekit run examples/graded.yaml
# The method on the productivity frontier (docs/EXPERIMENT.md, "The productivity frontier";
# `graded` in examples/frontier.yaml): the arm slows with the gap between a person and the
# critical band, so that a STOP sent at the next frame still has it at rest before a person
# at v_human (2.0 m/s, ISO 13855 near the hazard) could touch the band; it STOPs while it may
# still be faster than that, and moves again as soon as it is at rest and the limit allows.
#
# What the numbers assume, all of them measured or chosen for this simulated cell:
#   px_per_m 250         the paper's 440 px person is 1.76 m tall (walks 400 px/s = 1.6 m/s)
#   reaction_time_s      1 frame at 30 fps + 4 ms (the sim arm's command delay and a tick);
#                        add the detector's latency on a real cell
#   stopping_time_s      the sim arm's stop from a d_normal leg's cruise: 0.393 / 2 = 0.196 s
#   blend_s              the sim arm's ramp_fraction x d_normal = 0.2 x 5 s
#   robot reissue scaled d as a speed (UR: control_mode speed-slider, docs/UR.md); with the
#                        contract's re-issue (movej from where the arm is) OE is lower
# NOT a rated speed and separation function (docs/SSM.md).
source: {plugin: scenario, path: examples/scenarios/paper.yaml}   # run from the repository root
detector: {plugin: simulated, seed: 0}
tracker: {plugin: kalman, iou_min: 0.1, max_age_s: 1.0, predict: true, horizon_s: 0.0,
          max_speed_px_s: 1500}
zoner: {plugin: approach, px_per_m: 250, v_human_m_s: 2.0, reaction_time_s: 0.0373,
        stopping_time_s: 0.1964, speed_step: 0}
policy: {plugin: graded, stopping_time_s: 0.1964, blend_s: 1.0, settle_s: 0.1, speed_step: 0}
optimizer: direct            # d = d_normal / speed: the policy's bound on the arm assumes it
robot: {plugin: sim, reissue: scaled}
motion: {d_normal: 5, d_slow: 5, d_min: 4, d_max: 11, d_initial: 5, d_prev_update: per_frame}
telemetry: {summary: true}
runtime: {capture_thread: false}
