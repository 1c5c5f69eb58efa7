# Robust tuning of the default arm study's controller (configs/robot_arm.yaml's npgmv_constrained:
# N = 40, beta = 1, move profile [[1, 5], [4, 9]], PID-derived control costing, the torque rate
# limits +-3 N m per sample in its QP) by the paper's method (§6.2): stabilising PIDs mapped to
# NPGMV weights, ranked by Monte-Carlo, refined by gradient, guarded by validation.
#
#   npgmv tune configs/tune_robot_arm.yaml --out runs/tune            # see "Measured" below
#   npgmv tune configs/tune_robot_arm.yaml --out runs/tune --resume   # continue an interrupted run
#   npgmv run runs/tune/best.yaml                                     # the tuned controller
#
# What it does:
# 1. candidates (search.candidates, family pid): the config's PID (the study's PD gains, from
#    which its NPGMV weights are derived) and random PD gains per joint; each is screened on the
#    frozen linearisation of the NPGMV's model at rest (delay-free, paper §6.2; not the rate-limit
#    describing function: the QP keeps every move within the limit, so the limiter never acts,
#    and that test dropped 7 of 11 bounded candidates, the best among them); the survivors become
#    NPGMV weights
#    by §9 (Pc = the PID, Fc = F0/(1 - z^-1), F0 = (Ep E0)' scaled for N = 40 by the first-move
#    gain rule; see docs/algorithm.md). Screened-out candidates are listed in results.csv, not
#    simulated, except one nominal rollout each to measure the screen's hit rate.
# 2. every kept candidate on the train samples of the uncertain arm (the constrained QP in every
#    step of every rollout); CVaR of the per-sample cost; the 4 best and the start also on the
#    held-out and validation samples, the search best chosen among them by the final rule (4.);
# 3. Adam on the best candidate's log kp, log kd per joint and the control costing's scale,
#    through the exact §9 map and the closed loop with its QP (forward mode; the QP's derivative
#    is implicit, the KKT system at the active set it found: at this controller's qp.tol 1e-8 that
#    set is not always the exact one, 1-54 % off central differences per component on a 0.6 s
#    version of this loop, so the gradient's rollouts solve the QP to 1e-12: within 1.3e-3);
#    every step is evaluated on held-out and validation
#    samples (a wider uncertainty: lighter and heavier payloads, more friction); a step that
#    worsens the validation CVaR, adds validation divergences or pushes the frozen loop's
#    spectral radius above rho_max at the margin points is vetoed;
# 4. the final weights: fewest validation divergences, then the lowest held-out CVaR.
#
# The controller block below is configs/robot_arm.yaml's npgmv_constrained verbatim, and so is
# the PD (kept for `npgmv run best.yaml`); tests/test_tune_arm_config.py checks that the two
# files agree. Scenario: robot_arm.yaml's (point-to-point moves of 30-80 deg, each 0.5 s,
# minimum-jerk; coloured torque disturbance std 10 / 4 N m; measurement noise; the 3 N m per
# sample rate limit at the plant input; io_delay 1; the same uncertain arm), with its time line
# compressed to keep rollouts short: the same targets in the same order, each move start time t
# mapped to 0.1 + 0.4 (t - 0.3) s (0.6 s apart instead of 1.5 s; joint 2's last 1.98 -> 2.0),
# 2.6 s instead of 6 s. The search ranges are
# 1/2x..4x of the PD's kp and 1/4x..2x of its kd.
#
# Measured (float64, 2 CPU cores, 1-min load average 0.8-1.6: the machine nearly to itself):
# 4.0 min wall (3.9 min inside run_tune: build 8 s, search 101 s with the validated head, nominal
# runs 3 s, refinement 107 s, report 13 s). 12 PD candidates generated, 1 dropped (no weights:
# the first-move gain check), 11 kept + the start; the screen's hit rate on the nominal arm 1.0
# (11 kept bounded, none diverged: nothing for the delay-free screen to catch here). CVaR
# (train / held-out / validation): start 28.16 / 28.51 / 29.62; the train ranking's best
# (kp = [198, 196], kd = [7.79, 6.78]) 20.04 / 19.97 / 43.72 fails the validation rule, and so
# does the 4th (validation 300.2); search best (train rank 2, kp = [245, 172], kd = [29.5, 9.84])
# 22.50 / 22.43 / 22.57; refined (3 steps, none vetoed; kp = [193, 292], kd = [17.3, 5.64],
# control scale 1.29) 19.21 / 19.26 / 20.50: held-out -32.4 %, validation -30.8 %; no sample
# diverged at any stage on any set (mean RMS error on the held-out arms: start 10.6 / 11.1 deg,
# refined 9.9 / 4.6 deg). The train CVaR still fell ~3 % per step at the end.
#
# Units: angles written as signals are degrees (reference, noise, initial output) and so is `de`;
# torques N m; torque rates N m per sample; times s; gains act on rad (kp N m/rad, kd N m s/rad).

kind: tune
name: tune_robot_arm
description: >-
  §6.2 tuning of the default arm study's rate-constrained NPGMV (N = 40, PID-derived control
  costing, torque rate limits 3 N m per sample in its QP and at the plant): screened PD
  candidates, CVaR over the uncertain arm, refinement guarded by a wider validation uncertainty.
seed: 0
precision: float64

tune: npgmv_constrained   # the controller whose weights are tuned (an npgmv entry below)

search:
  candidates:
    family: pid          # pid (§6.2) | scales (kind: grid|random over axes) | gpc_weights
    kind: random         # random | grid (then kp, kd are lists of values)
    n: 12                # random PD gains (plus the start: the config's own PD)
    kp: {low: [50.0, 25.0], high: [400.0, 200.0]}   # [N m/rad], log-uniform per joint
    kd: {low: [5.0, 2.5], high: [40.0, 20.0]}       # [N m s/rad]
    ki: 0.0
    td: 0.0
    screen: delay_free   # delay_free (§6.2) | strict (with the loop delay, damping floor) | none
    rate_limit_screen: false  # the QP keeps every move within the 3 N m limit: the limiter never acts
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
  steps: 3               # Adam steps on log kp, log kd per joint and log of the costing's scale
  learning_rate: 0.2
  schedule: constant
  top_k: 1

validation:
  n: 16
  uncertainty:           # wider than plant.uncertainty: payload below and above the tuned range
    m1: {kind: uniform_frac, frac: 0.4}
    me: {kind: uniform, low: 0.8, high: 2.8}
    I1: {kind: uniform_frac, frac: 0.4}
    Ie: {kind: uniform_frac, frac: 0.4}
    d1: {kind: uniform, low: 0.0, high: 2.0}
    d2: {kind: uniform, low: 0.0, high: 2.0}
  veto: true
  tolerance: 0.0         # a step may not raise the validation CVaR at all
  rho_max: 1.0           # nor make a margin point's frozen loop unstable

scenario:
  Ts: 0.01
  duration: 2.6          # [s] (260 samples; the study: 6 s)
  substeps: 4
  initial_output: [0.0, 0.0]
  reference:
    kind: point_to_point
    points:              # per joint [start time s, target deg]; 0.1 + 0.4 (the study's - 0.3)
      - [[0.0, 0.0], [0.1, 60.0], [0.7, -20.0], [1.3, 40.0], [1.9, 0.0]]
      - [[0.0, 0.0], [0.3, -60.0], [0.9, 30.0], [1.5, -30.0], [2.0, 0.0]]
    move_time: 0.5       # [s], as in the study
  disturbance:
    std: [10.0, 4.0]
    pole: 0.9
  measurement_noise: [0.05, 0.05]
  samples: 32            # used by `npgmv run best.yaml`
  divergence:
    x_bound: [6.283, 6.283, 100.0, 100.0]
    u_bound: 10000.0
  io_delay: 1
  actuator:
    rate_limit: [3.0, 3.0]       # |tau(t) - tau(t-1)| [N m per sample], as in the study
    apply_to: [npgmv_constrained]
    limited_copies: [pd]
    inform_controller: true
  mc_chunk: 32

plant:
  kind: two_link_arm
  params: {m1: 1.0, l1: 1.0, me: 2.0, de: 30.0, I1: 0.12, lc1: 0.5, Ie: 0.25, lce: 0.6, d1: 0.0, d2: 0.0}
  uncertainty:           # the true arm per sample (the study's); the model stays nominal
    m1: {kind: uniform_frac, frac: 0.2}
    me: {kind: uniform_frac, frac: 0.2}
    I1: {kind: uniform_frac, frac: 0.2}
    Ie: {kind: uniform_frac, frac: 0.2}
    d1: {kind: uniform, low: 0.0, high: 1.0}
    d2: {kind: uniform, low: 0.0, high: 1.0}

controllers:
  pd:                    # configs/robot_arm.yaml's PD (not tuned; in best.yaml for comparison)
    type: pd
    kp: [100.0, 50.0]
    kd: [20.0, 10.0]

  npgmv_constrained:     # configs/robot_arm.yaml's constrained NPGMV, verbatim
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
