# DRAFT
kind: tune
name: tune_robot_arm
description: >-
  §6.2 tuning of the default arm study's rate-constrained NPGMV (N = 40, PID-derived control
  costing, torque rate limits 3 N m per sample in its QP and at the plant): screened PD
  candidates, CVaR over the uncertain arm, refinement guarded by a wider validation uncertainty.
seed: 0
precision: float64

tune: npgmv_constrained

search:
  candidates:
    family: pid
    kind: random
    n: 15
    kp: {low: [25.0, 12.5], high: [400.0, 200.0]}
    kd: {low: [5.0, 2.5], high: [80.0, 40.0]}
    ki: 0.0
    td: 0.0
    screen: delay_free
    rate_limit_screen: true
  chunk_size: 8
  rollout_batch: 16
  n_train: 16
  n_heldout: 16
  stability: false
  objective:
    kind: cvar
    alpha: 0.25
    diverged_penalty: 1000.0
    terms:
      tracking: 1.0
      effort: 0.05
      rate: 0.0
      violation: 0.0

refine:
  steps: 4
  learning_rate: 0.1
  schedule: constant
  top_k: 1

validation:
  n: 16
  uncertainty:
    m1: {kind: uniform_frac, frac: 0.4}
    me: {kind: uniform, low: 0.8, high: 2.8}
    I1: {kind: uniform_frac, frac: 0.4}
    Ie: {kind: uniform_frac, frac: 0.4}
    d1: {kind: uniform, low: 0.0, high: 2.0}
    d2: {kind: uniform, low: 0.0, high: 2.0}
  veto: true
  tolerance: 0.0
  rho_max: 1.0

scenario:
  Ts: 0.01
  duration: 3.0
  substeps: 4
  initial_output: [0.0, 0.0]
  reference:
    kind: point_to_point
    points:
      - [[0.0, 0.0], [0.2, 60.0], [0.9, -20.0], [1.6, 40.0], [2.3, 0.0]]
      - [[0.0, 0.0], [0.45, -60.0], [1.15, 30.0], [1.85, -30.0], [2.45, 0.0]]
    move_time: 0.5
  disturbance:
    std: [10.0, 4.0]
    pole: 0.9
  measurement_noise: [0.05, 0.05]
  samples: 32
  divergence:
    x_bound: [6.283, 6.283, 100.0, 100.0]
    u_bound: 10000.0
  io_delay: 1
  actuator:
    rate_limit: [3.0, 3.0]
    apply_to: [npgmv_constrained]
    limited_copies: [pd]
    inform_controller: true
  mc_chunk: 32

plant:
  kind: two_link_arm
  params: {m1: 1.0, l1: 1.0, me: 2.0, de: 30.0, I1: 0.12, lc1: 0.5, Ie: 0.25, lce: 0.6, d1: 0.0, d2: 0.0}
  uncertainty:
    m1: {kind: uniform_frac, frac: 0.2}
    me: {kind: uniform_frac, frac: 0.2}
    I1: {kind: uniform_frac, frac: 0.2}
    Ie: {kind: uniform_frac, frac: 0.2}
    d1: {kind: uniform, low: 0.0, high: 1.0}
    d2: {kind: uniform, low: 0.0, high: 1.0}

controllers:
  pd:
    type: pd
    kp: [100.0, 50.0]
    kd: [20.0, 10.0]

  npgmv_constrained:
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
      du_min: [-3.0, -3.0]
      du_max: [3.0, 3.0]
    qp: {iters: 30, tol: 1.0e-8}

output:
  figures: true
  formats: [png]
  dpi: 120
  trajectories: false
