# Robust tuning of the user plant's NPGMV weights (examples/own_plant/plant.py):
#
#   npgmv tune examples/own_plant/tune_own_plant.yaml
#
# Candidates scale the error weighting, the control weighting and the move weights; each is
# simulated on 16 Monte-Carlo samples of the uncertain outlet and pump constant; the best by
# CVaR is refined with optax and checked on 16 held-out samples.

kind: tune
name: tune_own_plant
seed: 0
precision: float64
tune: npgmv

plant:
  kind: python
  factory: "plant.py:make_plant"
  params: {level: 10.0}
  uncertainty:
    a1: {kind: uniform_frac, frac: 0.15}
    a2: {kind: uniform_frac, frac: 0.15}
    k: {kind: uniform_frac, frac: 0.15}

scenario:
  Ts: 2.0
  duration: 300.0
  substeps: 4
  reference:
    kind: waypoints
    relative: true
    waypoints: [[[0.0, 0.0], [20.0, 2.0], [150.0, -1.0]]]
    smoothing: 10.0
  disturbance: {std: 0.05, pole: 0.9}
  measurement_noise: 0.02
  io_delay: 1
  actuator: {u_min: 0.0, u_max: 10.0, apply_to: [npgmv]}

controllers:
  npgmv:
    type: npgmv
    horizon: 20
    beta: 1
    profile: [[1, 5], [4, 4]]
    weights:
      error: {num: [1.0]}
      control: {F0: 0.5}
      lambda: 0.5

search:
  candidates:
    kind: random
    n: 15
    axes:
      error_scale: {low: 0.3, high: 3.0, log: true}
      f0_scale: {low: 0.2, high: 5.0, log: true}
      lambda_scale: {low: 0.2, high: 5.0, log: true}
  chunk_size: 16
  n_train: 16
  n_heldout: 16
  objective:
    kind: cvar
    alpha: 0.25
    terms: {tracking: 1.0, effort: 0.5}
refine:
  steps: 5
  learning_rate: 0.05
  schedule: cosine

output: {figures: true, trajectories: false}
