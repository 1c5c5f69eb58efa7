# The PD baseline of the arm study, tuned by a reproducible criterion (issue: a "well-tuned PD"
# needs a script and a criterion):
#
#   npgmv sweep configs/sweep_pd_robot_arm.yaml
#
# Criterion: the robust objective mean + 1 std over 16 Monte-Carlo arms (masses and inertias
# +-20 %, joint damping 0..1) of the per-rollout cost  sum_j RMS(q_j error) [deg] + 0.02 sum_j
# std(tau_j) [N m], a diverged arm costing 1000 (so every gain pair that loses any sample is out).
# Grid: kp on joint 1 (joint 2 at half) x kd (joint 2 at half), 6 x 4 = 24 points (a coarser 5 x 5
# grid from kp 25 to 400 and kd 2.5 to 40 found the optimum inside this one; kd = 40 diverged on
# every arm), all batched in
# one compiled rollout (the gains are traced). The scenario, plant and controllers are copied from
# configs/robot_arm.yaml (a test checks they stay equal); only the PD is simulated (evaluate).
#
# Result (this machine, float64, seed 0): the best point is kp = [100, 50], kd = [20, 10], the
# PD of configs/robot_arm.yaml (the sweep's metrics.json / sweep.png hold every point's objective).

kind: sweep
name: sweep_pd_robot_arm
description: >-
  PD gains of the arm study by the robust criterion mean + std over 16 Monte-Carlo arms of
  sum RMS error [deg] + 0.02 sum torque std [N m].
seed: 0
precision: float64

grid:
  controllers.pd.kp: [[50.0, 25.0], [70.0, 35.0], [100.0, 50.0], [140.0, 70.0], [200.0, 100.0], [280.0, 140.0]]
  controllers.pd.kd: [[10.0, 5.0], [14.0, 7.0], [20.0, 10.0], [28.0, 14.0]]
mode: product
evaluate: [pd]
chunk_size: 32
objective:
  kind: mean_std
  kappa: 1.0
  diverged_penalty: 1000.0
  terms: {tracking: 1.0, effort: 0.02, rate: 0.0, violation: 0.0}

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
  samples: 16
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
  dpi: 120
  trajectories: false
