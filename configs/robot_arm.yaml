# Two-link robot arm, the earlier study scenario (smoothed steps), nominal arm.
#
#   npgmv run configs/robot_arm_smooth.yaml
#
# PD vs unconstrained vs torque-rate-constrained NPGMV on smoothed steps of 20-40 deg on both
# joints, coloured torque disturbances and measurement noise. The paper gives neither Ts, the
# reference, the noise levels nor the limits: every number below is this project's choice. The
# default study (configs/robot_arm.yaml) drives the arm harder; this one is kept for comparison.
#
# Units: the arm's angles are shown in degrees (reference, noise, initial output, y limits) and
# `de` is in degrees; torques N m, torque rates N m per sample, times s; gains act on rad.
# Per-joint values: a scalar (both joints) or a list [joint1, joint2]. No limit: .inf or null.

kind: run
name: robot_arm
description: >-
  Two-link arm, nominal parameters: PD vs unconstrained vs rate-constrained NPGMV on a smoothed
  step reference known in advance, with coloured torque disturbances and measurement noise.
seed: 0
precision: float64

scenario:
  Ts: 0.01               # sample time [s]
  duration: 8.0          # simulated time [s] (800 samples)
  substeps: 4            # RK4 substeps per sample for the true (continuous) arm
  initial_output: [0.0, 0.0]   # initial joint angles [deg], arm at rest
  reference:
    kind: waypoints      # per joint [time_s, angle_deg]; steps at different times (coupling)
    waypoints:
      - [[0.0, 0.0], [0.5, 30.0], [3.0, -20.0], [5.5, 10.0]]    # joint 1
      - [[0.0, 0.0], [1.0, -40.0], [3.5, 20.0], [6.0, 0.0]]     # joint 2
    interpolation: step
    smoothing: 0.2       # first-order smoothing time constant of the reference [s]
  disturbance:           # coloured torque disturbance w+ = pole w + sqrt(1 - pole^2) std e
    std: [5.0, 2.0]      # stationary std per joint [N m]
    pole: 0.9
  measurement_noise: [0.05, 0.05]   # white noise std on the measured angles [deg]
  samples: 1             # Monte-Carlo samples; 1 = nominal arm only
  divergence:
    x_bound: [6.283, 6.283, 10000.0, 10000.0]   # |q| [rad], |q'| [rad/s]
    u_bound: 10000.0     # |tau| [N m]
  io_delay: 1            # computation delay: tau computed at t acts from t+1
  actuator:              # limits at the plant input of the predictive controllers
    rate_limit: [15.0, 15.0]     # |tau(t) - tau(t-1)| [N m per sample]
    apply_to: [npgmv, npgmv_constrained]
    limited_copies: [pd]         # also run the PD with these limits, as pd_limited
    inform_controller: true      # the predictive controllers are told the limited torque
  mc_chunk: 64

plant:
  kind: two_link_arm
  params: {m1: 1.0, l1: 1.0, me: 2.0, de: 30.0, I1: 0.12, lc1: 0.5, Ie: 0.25, lce: 0.6, d1: 0.0, d2: 0.0}
  uncertainty: {}

controllers:
  pd:
    type: pd
    kp: [200.0, 100.0]   # [N m / rad]
    kd: [20.0, 10.0]     # [N m s / rad]
    derivative: error
    derivative_filter: 0.0

  npgmv:                 # unconstrained NPGMV (the plant input is still rate limited)
    type: npgmv
    horizon: 40          # N (0.4 s ahead)
    delay: 1             # k [samples] = io_delay
    beta: 1
    profile: [[1, 5], [4, 9]]    # 14 moves: one per sample for 5 samples, then one every 4
    scheduling: previous
    estimator: kalman
    discretisation: zoh
    relative_degree: auto
    weights:
      error: {num: [100.0], den: [1.0]}   # Pc = 100 on e = r - q [rad]
      control: {F0: [0.0, 0.0], scale: 1.0, dynamic: null}   # F0 = 0: this is GPC
      lambda: 0.1
    qp: {iters: 30, tol: 1.0e-8}
    solver: auto
    newton_iters: 20

  npgmv_constrained:     # the same controller with the torque rate limits in its QP
    type: npgmv
    horizon: 40
    delay: 1
    beta: 1
    profile: [[1, 5], [4, 9]]
    discretisation: zoh
    weights:
      error: {num: [100.0], den: [1.0]}
      control: {F0: [0.0, 0.0], scale: 1.0, dynamic: null}
      lambda: 0.1
    limits:
      du_min: [-15.0, -15.0]   # torque change per sample [N m]
      du_max: [15.0, 15.0]
      soft_penalty: 10000.0
    qp: {iters: 30, tol: 1.0e-8}

output:
  figures: true
  formats: [png]
  dpi: 150
  trajectories: true
