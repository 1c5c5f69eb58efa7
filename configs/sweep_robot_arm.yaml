# Sweep of the unconstrained NPGMV over horizon x move weight on the uncertain two-link arm.
#
#   npgmv sweep configs/sweep_robot_arm.yaml --out runs/sweep          # ~1-2 min on 2 CPU cores
#   npgmv sweep configs/sweep_robot_arm.yaml --out runs/sweep --resume # continue an interrupted one
#   npgmv sweep configs/sweep_robot_arm.yaml --set 'grid={controllers.npgmv.weights.lambda: [0.1, 1]}'
#
# Each grid point is the study below with the point's values applied (and validated) and is
# simulated on the same 16 Monte-Carlo samples of the uncertain arm. The horizon changes shapes:
# one compiled rollout per horizon ("group"); lambda is a traced weight: the four lambdas of a
# horizon run as ONE batched rollout (vmap over the stacked weights x the samples). Reported per
# point: the robust objective (CVaR of the per-sample cost, as in tune_robot_arm.yaml), the mean
# RMS errors and torque spreads, diverged samples; sweep.png (objective vs each swept field),
# pareto.png (tracking vs effort).
#
# Units: angles written as signals are degrees (reference, q0, noise, y limits) and so is `de`;
# torques N m; torque rates N m per sample; times s; gains act on rad. Per-joint values are a
# scalar (same for both joints) or a list [joint1, joint2]. Infinite limits: .inf or null.

kind: sweep
name: sweep_robot_arm
description: >-
  Robust objective (CVaR over the uncertain arm) of the unconstrained NPGMV over its horizon and
  move weight Lambda; masses, inertias +-20 %, joint damping 0..2.
seed: 0
precision: float64      # float64 | float32 (on this CPU float64 is no slower, and gradients are exact)

grid:                    # dotted field path -> values (each validated against the schema)
  controllers.npgmv.horizon: [5, 10, 20]            # static (shapes): one compile per value
  controllers.npgmv.weights.lambda: [0.03, 0.1, 0.3, 1.0]   # traced: batched per horizon
mode: product            # product (every combination) | zip (the i-th values together)
evaluate: [npgmv]        # controllers simulated at each point (null: those the grid names)
chunk_size: 64           # points per batched call within a group

objective:               # per-rollout cost and robust objective, as in tune_robot_arm.yaml
  kind: cvar
  alpha: 0.25            # mean over the worst 25 % of the samples (4 of 16)
  kappa: 1.0
  diverged_penalty: 1000.0
  terms: {tracking: 1.0, effort: 0.05, rate: 0.0, violation: 0.0}

scenario:
  Ts: 0.01               # sample time [s]
  duration: 3.0          # simulated time [s] (300 samples)
  substeps: 4            # RK4 substeps per sample for the true (continuous) arm
  initial_output: [0.0, 0.0]     # initial joint angles [deg], arm at rest
  reference:
    # robot_arm.yaml's steps (tens of degrees on both joints, at different times), 1 s apart
    waypoints:
      - [[0.0, 0.0], [0.3, 30.0], [1.3, -20.0], [2.3, 10.0]]    # joint 1
      - [[0.0, 0.0], [0.5, -40.0], [1.5, 20.0], [2.5, 0.0]]     # joint 2
    interpolation: step
    smoothing: 0.2       # first-order smoothing time constant of the reference [s]
  disturbance:
    std: [5.0, 2.0]      # stationary std of the torque disturbance per joint [N m]
    pole: 0.9
  measurement_noise: [0.05, 0.05]
  samples: 16            # Monte-Carlo samples per point (1 = the nominal arm)
  divergence:
    x_bound: [6.283, 6.283, 10000.0, 10000.0]
    u_bound: 10000.0
  io_delay: 1            # tau computed at t acts from t+1
  actuator:              # torque rate limits at the plant input of the predictive controllers
    rate_limit: [20.0, 20.0]
    apply_to: [npgmv, npgmv_constrained]
    inform_controller: true
  mc_chunk: 32

plant:
  kind: two_link_arm
  params:                # Slotine & Li's arm (docs/algorithm.md §12); `de` in degrees
    m1: 1.0
    l1: 1.0
    me: 2.0
    de: 30.0
    I1: 0.12
    lc1: 0.5
    Ie: 0.25
    lce: 0.6
    d1: 0.0
    d2: 0.0
  uncertainty:           # the TRUE arm per sample; the controller keeps the nominal model
    m1: {kind: uniform_frac, frac: 0.2}   # nominal * U[0.8, 1.2]
    me: {kind: uniform_frac, frac: 0.2}
    I1: {kind: uniform_frac, frac: 0.2}
    Ie: {kind: uniform_frac, frac: 0.2}
    d1: {kind: uniform, low: 0.0, high: 2.0}   # viscous friction [N m s]
    d2: {kind: uniform, low: 0.0, high: 2.0}

controllers:             # robot_arm.yaml's controllers; `evaluate` picks those simulated
  pd:
    type: pd
    kp: [200.0, 100.0]
    kd: [20.0, 10.0]
    derivative: error
    derivative_filter: 0.0

  npgmv:                 # robot_arm.yaml's unconstrained NPGMV (the swept fields override it)
    type: npgmv
    horizon: 10
    delay: 1
    beta: 1
    profile: null
    scheduling: previous
    estimator: kalman
    discretisation: zoh
    relative_degree: auto
    weights:
      error: {num: [100.0], den: [1.0]}   # Pc = 100 on e = r - q [rad], both joints
      pid_form: auto
      control: {F0: [0.0, 0.0], scale: 1.0, dynamic: null}
      lambda: 0.1
    noise: {process_std: null, measurement_std: null}
    limits: {}
    qp: {iters: 30, tol: 1.0e-8}
    solver: auto
    newton_iters: 20

  npgmv_constrained:
    type: npgmv
    horizon: 10
    delay: 1
    beta: 1
    profile: null
    scheduling: previous
    estimator: kalman
    discretisation: zoh
    relative_degree: auto
    weights:
      error: {num: [100.0], den: [1.0]}
      pid_form: auto
      control: {F0: [0.0, 0.0], scale: 1.0, dynamic: null}
      lambda: 0.1
    noise: {process_std: null, measurement_std: null}
    limits:
      du_min: [-20.0, -20.0]
      du_max: [20.0, 20.0]
      soft_penalty: 10000.0
    qp: {iters: 30, tol: 1.0e-8}
    solver: auto
    newton_iters: 20

output:
  figures: true          # sweep.png, pareto.png
  formats: [png]
  dpi: 120
  trajectories: false
