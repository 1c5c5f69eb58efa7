# Benchmark: §6.2 tuning of the arm's unconstrained NPGMV on configs/robot_arm_smooth.yaml's
# scenario (15 N m per sample rate limit, that study's PD 200/100, 20/10), kept beside
# configs/tune_robot_arm.yaml (the default study's constrained NPGMV under its 3 N m per sample
# limit) and configs/tune_robot_arm_scales.yaml (the GPC-weight search), so the three can be
# compared. The paper's method: stabilising PIDs mapped to NPGMV weights, ranked by Monte-Carlo,
# refined by gradient, guarded by validation.
#
#   npgmv tune configs/tune_robot_arm_smooth.yaml --out runs/tune_smooth     # see "Measured" below
#   npgmv tune configs/tune_robot_arm_smooth.yaml --out runs/tune_smooth --resume
#   npgmv run runs/tune_smooth/best.yaml                                     # the study, tuned
#
# What it does:
# 1. candidates (search.candidates, family pid): the config's PID (controllers.npgmv.weights.error,
#    the PD baseline's gains) and random PD gains per joint; each is screened on the frozen
#    linearisation of the NPGMV's model at rest (delay-free, paper §6.2, plus the describing
#    function of the torque rate limit); the survivors become NPGMV weights by §9 (Pc = the PID,
#    Fc = F0/(1 - z^-1), F0 = (Ep E0)' scaled for N = 40 by the first-move gain rule; see
#    docs/algorithm.md). Screened-out candidates are listed in results.csv, not simulated, except
#    one nominal rollout each to measure the screen's hit rate.
# 2. every kept candidate on the train samples of the uncertain arm; CVaR of the per-sample cost;
# 3. Adam on the best candidate's log kp, log kd per joint and the control-costing scale, through
#    the exact §9 map (best.yaml writes the gains back with F0: auto); every step is evaluated on
#    held-out and validation samples (a wider uncertainty: lighter payloads, more friction); a
#    step that worsens the validation CVaR, adds validation divergences or pushes the frozen
#    loop's spectral radius above rho_max at the margin points is vetoed;
# 4. the final weights: fewest validation divergences, then the lowest held-out CVaR.
#
# Scenario: configs/robot_arm_smooth.yaml's (smoothed steps of 20-40 deg, torque disturbance,
# measurement noise, 15 N m per sample rate limit at the plant input), its waypoints compressed
# into 3 s (1 s apart) to keep rollouts short. To re-point this file at another arm study, copy
# that study's scenario block and its npgmv controller (horizon, profile, weights) below; the
# search ranges are about 1/4x..4x of the PD gains.
#
# Measured (float64, 2 CPU cores shared, 1-min load average 4.3-6.4, median 5.2; the job got 68 %
# of a core-pair): 6.9 min wall (build 33 s, search 92 s, nominal runs 4 s, refinement 239 s,
# report 25 s). 23 PD candidates generated, 2 dropped (no positive first-move gain for the N = 40
# costing), 21 kept + the start; the screen's hit rate on the nominal arm 0.90 (19 kept bounded,
# 2 kept diverged). CVaR (train / held-out / validation): start 8.79 / 8.86 / 10.45, search best
# (kp = [415, 327], kd = [53.3, 15.5]) 6.44 / 6.39 / 7.49, refined (6 steps, none vetoed)
# 4.99 / 5.04 / 5.67: held-out -43 %, validation -46 %; no sample diverged at any stage.
#
# Units: angles written as signals are degrees (reference, noise, initial output) and so is `de`;
# torques N m; torque rates N m per sample; times s; gains act on rad (kp N m/rad, kd N m s/rad).

kind: tune
name: tune_robot_arm_smooth
description: >-
  §6.2 tuning of the arm's NPGMV (N = 40, PID-derived control costing): screened PD candidates,
  CVaR over the uncertain arm (masses, inertias +-20 %, joint damping 0..2), refinement guarded by
  a wider validation uncertainty.
seed: 0
precision: float64

tune: npgmv

search:
  candidates:
    family: pid          # pid (§6.2) | scales (kind: grid|random over axes) | gpc_weights
    kind: random         # random | grid (then kp, kd are lists of values)
    n: 23                # random PD gains (plus the start: the config's own PD)
    kp: {low: [50.0, 25.0], high: [800.0, 400.0]}   # [N m/rad], log-uniform per joint
    kd: {low: [5.0, 2.5], high: [80.0, 40.0]}       # [N m s/rad]
    ki: 0.0
    td: 0.0
    screen: delay_free   # delay_free (§6.2) | strict (with the loop delay, damping floor) | none
    rate_limit_screen: true   # with the scenario's actuator rate limit (describing function)
  chunk_size: 8          # candidates per resumable chunk
  rollout_batch: 16      # rollouts per compiled call
  n_train: 16            # Monte-Carlo samples that rank and refine
  n_heldout: 16          # further samples, only evaluated (and in the final choice)
  stability: false       # frozen-loop radius of every candidate (the guard checks the refined ones)
  objective:
    kind: cvar           # mean | mean_std | cvar | worst
    alpha: 0.25          # mean over the worst 25 % of the samples
    diverged_penalty: 1000.0
    terms:
      tracking: 1.0      # RMS error of q [deg], summed over joints
      effort: 0.05       # std of tau [N m] (0.05 N m ~ 1 deg)
      rate: 0.0
      violation: 0.0

refine:
  steps: 6               # Adam steps on log kp, log kd per joint and log of the costing's scale
  learning_rate: 0.1
  schedule: constant
  top_k: 1

validation:
  n: 16
  uncertainty:           # wider than plant.uncertainty: payload below and above the tuned range
    m1: {kind: uniform_frac, frac: 0.4}
    me: {kind: uniform, low: 0.8, high: 2.8}
    I1: {kind: uniform_frac, frac: 0.4}
    Ie: {kind: uniform_frac, frac: 0.4}
    d1: {kind: uniform, low: 0.0, high: 3.0}
    d2: {kind: uniform, low: 0.0, high: 3.0}
  veto: true
  tolerance: 0.0         # a step may not raise the validation CVaR at all
  rho_max: 1.0           # nor make a margin point's frozen loop unstable

scenario:
  Ts: 0.01
  duration: 3.0          # 300 samples
  substeps: 4
  initial_output: [0.0, 0.0]
  reference:
    kind: waypoints
    waypoints:
      - [[0.0, 0.0], [0.3, 30.0], [1.3, -20.0], [2.3, 10.0]]    # joint 1
      - [[0.0, 0.0], [0.5, -40.0], [1.5, 20.0], [2.5, 0.0]]     # joint 2
    interpolation: step
    smoothing: 0.2
  disturbance:
    std: [5.0, 2.0]
    pole: 0.9
  measurement_noise: [0.05, 0.05]
  samples: 32            # used by `npgmv run best.yaml`
  divergence:
    x_bound: [6.283, 6.283, 10000.0, 10000.0]
    u_bound: 10000.0
  io_delay: 1
  actuator:
    rate_limit: [15.0, 15.0]
    apply_to: [npgmv]
    limited_copies: [pd]
    inform_controller: true
  mc_chunk: 32

plant:
  kind: two_link_arm
  params: {m1: 1.0, l1: 1.0, me: 2.0, de: 30.0, I1: 0.12, lc1: 0.5, Ie: 0.25, lce: 0.6, d1: 0.0, d2: 0.0}
  uncertainty:           # the TRUE arm per sample; the controller keeps the nominal model
    m1: {kind: uniform_frac, frac: 0.2}
    me: {kind: uniform_frac, frac: 0.2}
    I1: {kind: uniform_frac, frac: 0.2}
    Ie: {kind: uniform_frac, frac: 0.2}
    d1: {kind: uniform, low: 0.0, high: 2.0}
    d2: {kind: uniform, low: 0.0, high: 2.0}

controllers:
  pd:                    # configs/robot_arm_smooth.yaml's PD (not tuned; in best.yaml for comparison)
    type: pd
    kp: [200.0, 100.0]
    kd: [20.0, 10.0]
    derivative: error
    derivative_filter: 0.0

  npgmv:                 # the study's NPGMV with the PID-derived control costing
    type: npgmv
    horizon: 40
    delay: 1
    beta: 1
    profile: [[1, 5], [4, 9]]
    scheduling: previous
    estimator: kalman
    discretisation: zoh
    relative_degree: auto
    weights:
      error: {kp: [200.0, 100.0], kd: [20.0, 10.0]}   # the PD's gains as Pc = K
      control: {F0: auto, scale: 1.0}                 # F0 = (Ep E0)', horizon_scaling: gain
      lambda: 0.0

output:
  figures: true
  formats: [png]
  dpi: 120
  trajectories: false
