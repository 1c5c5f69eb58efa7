# The two-link robot-arm study (the paper's §8, Table 1, Figs 6-7), nominal arm.
#
#   npgmv run configs/robot_arm.yaml                       # nominal arm
#   npgmv run configs/robot_arm.yaml --samples 64          # Monte-Carlo over plant.uncertainty
#
# The paper's comparison: a PD baseline, unconstrained NPGMV and NPGMV with torque rate limits
# "taken account of directly" (QP), on a changing reference with stochastic disturbances; plus the
# same NPGMV with zero control weighting (GPC) to show what the control costing does, and the PD
# once more under the predictive controllers' rate limits (pd_limited). The paper publishes
# neither Ts, the reference, the noise levels nor the limits: every number here is ours.
#
# - reference: point-to-point moves of 30-80 deg on both joints (minimum-jerk, 0.5 s each), at
#   different times so the coupling shows, as a manipulator is driven;
# - disturbance: coloured torque noise; measurement noise on the angles;
# - limits: torque rate 3 N m per sample at the plant input of the predictive controllers (it
#   binds during the moves: see clipped_fraction), also in the constrained one's QP;
# - PD: the best of a kp x kd grid by a robust criterion (configs/sweep_pd_robot_arm.yaml: mean +
#   std over Monte-Carlo arms of the RMS error plus a torque term; result in that file);
# - NPGMV: its weights derived from that PD (paper §6.2: Pc = the PD, Fc = F0/(1 - z^-1) with
#   F0 = (Ep E0)' at the operating point, the horizon-aware scaling for N = 40).
#
# Units: angles in degrees (reference, noise, initial output, y limits) and `de`; torques N m,
# torque rates N m per sample, times s; gains act on rad. Per-joint values: a scalar or a list.

kind: run
name: robot_arm
description: >-
  Two-link arm, nominal parameters: PD, GPC, unconstrained NPGMV and rate-constrained NPGMV on
  point-to-point moves with coloured torque disturbances, measurement noise and torque rate limits.
seed: 0
precision: float64

scenario:
  Ts: 0.01               # [s]
  duration: 6.0          # [s] (600 samples)
  substeps: 4            # RK4 substeps per sample of the true arm
  initial_output: [0.0, 0.0]
  reference:
    kind: point_to_point
    points:              # per joint [start time s, target deg]
      - [[0.0, 0.0], [0.3, 60.0], [1.8, -20.0], [3.3, 40.0], [4.8, 0.0]]
      - [[0.0, 0.0], [0.8, -60.0], [2.3, 30.0], [3.8, -30.0], [5.0, 0.0]]
    move_time: 0.5       # [s]
  disturbance:
    std: [10.0, 4.0]     # stationary torque-disturbance std per joint [N m]
    pole: 0.9
  measurement_noise: [0.05, 0.05]   # [deg]
  samples: 1
  divergence:
    x_bound: [6.283, 6.283, 100.0, 100.0]   # |q| [rad], |q'| [rad/s]
    u_bound: 10000.0     # |tau| [N m]
  io_delay: 1            # tau computed at t acts from t+1
  actuator:
    rate_limit: [3.0, 3.0]       # |tau(t) - tau(t-1)| [N m per sample]
    apply_to: [gpc, npgmv, npgmv_constrained]
    limited_copies: [pd]
    inform_controller: true
  mc_chunk: 32

plant:
  kind: two_link_arm
  params: {m1: 1.0, l1: 1.0, me: 2.0, de: 30.0, I1: 0.12, lc1: 0.5, Ie: 0.25, lce: 0.6, d1: 0.0, d2: 0.0}
  uncertainty:           # the true arm over Monte-Carlo samples (--samples S)
    m1: {kind: uniform_frac, frac: 0.2}
    me: {kind: uniform_frac, frac: 0.2}
    I1: {kind: uniform_frac, frac: 0.2}
    Ie: {kind: uniform_frac, frac: 0.2}
    d1: {kind: uniform, low: 0.0, high: 1.0}
    d2: {kind: uniform, low: 0.0, high: 1.0}

controllers:
  pd:                    # the sweep's best (configs/sweep_pd_robot_arm.yaml)
    type: pd
    kp: [100.0, 50.0]    # [N m / rad]
    kd: [20.0, 10.0]      # [N m s / rad]

  gpc:                   # the NPGMV below with zero control weighting: exactly GPC
    type: npgmv
    horizon: 40
    beta: 1
    profile: [[1, 5], [4, 9]]    # 14 moves over N + 1 = 41 samples
    weights:
      error: {kp: [100.0, 50.0], kd: [20.0, 10.0]}
      control: {F0: [0.0, 0.0]}
      lambda: 0.0
    solver: gpc

  npgmv:                 # PID-derived weights (paper §6.2) from the PD above
    type: npgmv
    horizon: 40
    beta: 1
    profile: [[1, 5], [4, 9]]
    weights:
      error: {kp: [100.0, 50.0], kd: [20.0, 10.0]}
      pid_form: position # absolute form: Fc = F0 / (1 - z^-1)
      control: {F0: auto, horizon_scaling: gain}
      lambda: 0.0

  npgmv_constrained:     # the same, the torque rate limits in its QP
    type: npgmv
    horizon: 40
    beta: 1
    profile: [[1, 5], [4, 9]]
    weights:
      error: {kp: [100.0, 50.0], kd: [20.0, 10.0]}
      pid_form: position
      control: {F0: auto, horizon_scaling: gain}
      lambda: 0.0
    limits:
      du_min: [-3.0, -3.0]   # [N m per sample]
      du_max: [3.0, 3.0]
    qp: {iters: 30, tol: 1.0e-8}

output:
  figures: true
  formats: [png]
  dpi: 150
  trajectories: true
