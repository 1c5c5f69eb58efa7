# Robust tuning of NPGMV on the quadruple tank at its non-minimum-phase point P+:
#
#   npgmv tune configs/tune_quadruple_tank.yaml
#
# The true tanks' valve ratios gamma1, gamma2 (kept below 0.5 each: gamma1 + gamma2 < 1 stays
# non-minimum phase) and outlet areas vary over the Monte-Carlo samples; the controller keeps the
# nominal model. Candidates scale the error weighting, the control weighting F0 and the move
# weights; every candidate is simulated on every training sample in one batched rollout, ranked by
# CVaR (the mean of the worst 25 %), the best refined by optax and checked on held-out samples.

kind: tune
name: tune_quadruple_tank
description: >-
  Quadruple tank at P+: robust (CVaR) choice and refinement of the NPGMV weights over uncertain
  valve ratios and outlet areas.
seed: 0
precision: float64
tune: npgmv

plant:
  kind: quadruple_tank
  params: {operating_point: P+}
  uncertainty:
    gamma1: {kind: uniform, low: 0.39, high: 0.47}
    gamma2: {kind: uniform, low: 0.30, high: 0.38}
    a1: {kind: uniform_frac, frac: 0.05}
    a2: {kind: uniform_frac, frac: 0.05}
    a3: {kind: uniform_frac, frac: 0.05}
    a4: {kind: uniform_frac, frac: 0.05}

scenario:
  Ts: 5.0
  duration: 1000.0
  substeps: 5
  reference:
    kind: waypoints
    relative: true
    waypoints:
      - [[0.0, 0.0], [50.0, 1.0]]
      - [[0.0, 0.0], [500.0, 1.0]]
    smoothing: 20.0
  disturbance: {std: [0.03, 0.03], pole: 0.95}
  measurement_noise: [0.02, 0.02]
  io_delay: 1
  divergence: {u_bound: 50.0}
  actuator:
    u_min: [0.0, 0.0]
    u_max: [10.0, 10.0]
    apply_to: [npgmv]

controllers:
  npgmv:                 # the start: configs/quadruple_tank.yaml's gpc-like weights, W1 = I
    type: npgmv
    horizon: 29
    beta: 1
    profile: [[1, 2], [2, 4], [4, 5]]
    input_model: identity
    weights:
      error: {num: [1.0]}
      control: {F0: [2.0, 2.0]}
      lambda: 1.0

search:
  candidates:
    kind: random
    n: 23
    axes:
      error_scale: {low: 0.3, high: 3.0, log: true}
      f0_scale: {low: 0.1, high: 10.0, log: true}
      lambda_scale: {low: 0.3, high: 3.0, log: true}
  chunk_size: 24
  n_train: 16
  n_heldout: 16
  objective:
    kind: cvar
    alpha: 0.25
    diverged_penalty: 100.0
    terms: {tracking: 1.0, effort: 0.2}   # cm and V
refine:
  steps: 6
  learning_rate: 0.05
  schedule: cosine

output: {figures: true, formats: [png], dpi: 120, trajectories: false}
