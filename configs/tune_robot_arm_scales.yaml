# Benchmark: the earlier robust search of the arm's NPGMV weights (family scales: GPC-type error
# weightings, F0 = 0), kept beside configs/tune_robot_arm.yaml (the paper's §6.2 path) so the two
# can be compared.
#
#   npgmv tune configs/tune_robot_arm_scales.yaml --out runs/tune_scales
#   npgmv tune configs/tune_robot_arm_scales.yaml --out runs/tune_scales --resume
#   npgmv run runs/tune_scales/best.yaml
#
# What it does: 48 candidate weightings (the weights below, then 47 random draws of the PID gains
# kp, kd of the error weighting Pc per joint and of a per-joint scale of the move weights
# Lambda) are simulated on 32 Monte-Carlo samples of the uncertain arm each, in batched rollouts
# (vmap over candidates x samples); each candidate gets the CVaR of its per-sample cost; the
# best one is refined by gradient descent (optax Adam on the log of kp, kd, Lambda per joint,
# through the differentiable rollouts) and the start, the search's best and the refined weights
# are compared on 32 further (held-out) samples.
#
# Why the derivative weighting: with the start's static Pc = 100 the loop is fragile on the
# uncertain arm (about a third of the samples diverge once the torque rate limit bites after the
# reference steps); scaling Pc and Lambda alone only moves their ratio and does not fix it, while
# a derivative term kd (1 - z^-1)/Ts in Pc (penalising the predicted error's rate) does.
#
# Budget (2 CPU cores, float64, compile included): one 3 s rollout of this controller costs about
# 0.03-0.1 s, a refinement step about 7x that per sample (forward mode, 6 parameters); the counts
# below fit in 10 minutes with room for a loaded machine.
# Measured before the validation guard (float64, 2 shared cores, load ~5): 2.8 min wall (search
# 48 s, stability 17 s, refinement 82 s); held-out CVaR: start 1000 (14 of 32 samples diverged, each costing the
# penalty), search best 5.22, refined 4.97 (none diverged).
# The controller is robot_arm.yaml's unconstrained NPGMV as it was with N = 10 and no move
# profile (robot_arm.yaml now uses N = 40 with a profile, ~2.4x the cost per step).
# The scenario is robot_arm.yaml's with the reference waypoints compressed into 3 s (same steps,
# 1 s apart instead of 2.5 s) to keep the rollouts short.
#
# Units: angles written as signals are degrees (reference, q0, noise, y limits) and so is `de`;
# torques N m; torque rates N m per sample; times s; gains act on rad. Per-joint values are a
# scalar (same for both joints) or a list [joint1, joint2]. Infinite limits: .inf or null.

kind: tune
name: tune_robot_arm_scales
description: >-
  Robust (CVaR over the uncertain arm) search and gradient refinement of the unconstrained NPGMV
  weights Pc and Lambda on the two-link arm; masses, inertias +-20 %, joint damping 0..2.
seed: 0
precision: float64      # float64 | float32 (on this CPU float64 is no slower, and gradients are exact)

tune: npgmv              # the controller whose weights are tuned (an npgmv entry below)

search:
  candidates:
    # Candidate 0 is always the weights written in controllers.npgmv (the start). Axes:
    #   error_scale  multiplies Pc per joint          f0_scale      multiplies F0 (+ dynamic part)
    #   lambda_scale multiplies Lambda per joint      kp, ki, kd    PID gains of a PID Pc
    # kind: grid takes the Cartesian product of value lists, e.g.
    #   {kind: grid, axes: {error_scale: [0.5, 1.0, 2.0], lambda_scale: [0.3, 1.0, 3.0]}}
    # kind: random draws n candidates; a per-joint range [lo1, lo2] draws each joint on its own.
    kind: random
    n: 47
    axes:
      kp: {low: [30.0, 30.0], high: [300.0, 300.0], log: true}   # Pc = kp + kd (1 - z^-1)/Ts
      kd: {low: [0.2, 0.2], high: [5.0, 5.0], log: true}         # [s]: kd = 1 ~ kp 100 at Ts
      lambda_scale: {low: [0.5, 0.5], high: [4.0, 4.0], log: true}  # Lambda = 0.1 * scale
  chunk_size: 16         # candidates per batched call (x 32 samples = 512 rollouts per call)
  n_train: 32            # Monte-Carlo samples that rank and refine the candidates
  n_heldout: 32          # further samples, only for reporting start / search best / refined
  stability: true        # frozen-loop spectral radius and small-gain margin per candidate
  objective:
    kind: cvar           # mean | mean_std (mean + kappa std) | cvar | worst
    alpha: 0.25          # cvar: mean over the worst 25 % of the samples (8 of 32)
    kappa: 1.0           # mean_std only
    diverged_penalty: 1000.0   # cost of a diverged sample (counted, never averaged in silently)
    terms:               # per-rollout cost = sum over joints of the weighted metrics
      tracking: 1.0      # RMS error of q [deg]
      effort: 0.05       # std of tau [N m]  (0.05 N m ~ 1 deg: 100 N m of spread ~ 5 deg)
      rate: 0.0          # max |Δtau| [N m per sample]
      violation: 0.0

refine:
  steps: 10              # Adam steps on log kp, log kd, log Lambda per joint (6 parameters)
  learning_rate: 0.05    # in log space: ~5 % change per step (0.1 overshot onto the stability
                         # edge: train still fell, 3 of 32 held-out samples diverged)
  schedule: cosine       # constant | cosine | exponential
  top_k: 1               # candidates refined (the best of the search)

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
  samples: 32            # used by `npgmv run best.yaml` (the tune uses search.n_train/n_heldout)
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
  params:                # Slotine & Li's arm; `de` in degrees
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

controllers:             # robot_arm.yaml's controllers; only `npgmv` is tuned (and simulated here)
  pd:
    type: pd
    kp: [200.0, 100.0]
    kd: [20.0, 10.0]
    derivative: error
    derivative_filter: 0.0

  npgmv:                 # the start of the search: robot_arm.yaml's unconstrained NPGMV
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
      # Pc = 100 on e = r - q [rad], both joints: robot_arm.yaml's {num: [100]}, written as a PID
      # so that the candidates can add derivative weighting (with an explicit F0 the PID enters
      # as Pc = K(z^-1) = kp + ki Ts/(1 - z^-1) + kd (1 - z^-1)/(Ts + td (1 - z^-1)))
      error: {kp: 100.0, ki: 0.0, kd: 0.0, td: 0.0}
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
  figures: true          # ranking.png, pareto.png, refinement.png
  formats: [png]
  dpi: 120
  trajectories: false
