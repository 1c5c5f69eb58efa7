# Two-link robot arm study (docs/algorithm.md §12), Monte-Carlo over uncertain arm parameters.
#
#   npgmv run configs/robot_arm_mc.yaml                 # 256 samples
#   npgmv run configs/robot_arm_mc.yaml --samples 16    # quick look
#
# Same scenario and controllers as robot_arm.yaml (the controllers keep the NOMINAL model: only
# the true plant varies), with masses and inertias +-20 % and joint damping between 0 and 2 N m s.
# Each sample also draws its own disturbance and noise realisation from `seed`. Reported per
# controller: distributions of RMS error of q1, q2 [deg] and std of tau1, tau2 [N m], and the
# number of diverged samples (flagged, never averaged in).
#
# Units: angles written as signals are degrees (reference, q0, noise, y limits) and so is `de`;
# torques N m; torque rates N m per sample; times s; gains act on rad. Per-joint values are a
# scalar (same for both joints) or a list [joint1, joint2]. Infinite limits: .inf or null.

kind: run
name: robot_arm_mc
description: >-
  Two-link arm, Monte-Carlo over masses, inertias (+-20 %) and joint damping (0..2): PD vs
  unconstrained vs rate-constrained NPGMV, all designed on the nominal arm.
seed: 0
precision: float64      # float64 | float32 (the QP's normal equations square the conditioning)

scenario:
  Ts: 0.01               # sample time [s]
  duration: 8.0          # simulated time [s] (800 samples)
  substeps: 4            # RK4 substeps per sample for the true (continuous) arm
  initial_output: [0.0, 0.0]     # initial joint angles [deg], arm at rest
  reference:
    # per joint: [time_s, angle_deg] waypoints; steps of tens of degrees on both joints, at
    # different times so the coupling between the joints shows.
    waypoints:
      - [[0.0, 0.0], [0.5, 30.0], [3.0, -20.0], [5.5, 10.0]]    # joint 1
      - [[0.0, 0.0], [1.0, -40.0], [3.5, 20.0], [6.0, 0.0]]     # joint 2
    interpolation: step  # step: jump at each waypoint; linear: ramp between waypoints
    smoothing: 0.2       # first-order smoothing time constant of the reference [s]
  disturbance:
    std: [5.0, 2.0]      # stationary std of the torque disturbance per joint [N m]
    pole: 0.9            # colouring filter w+ = pole w + sqrt(1 - pole^2) std e; 0 = white
  measurement_noise: [0.05, 0.05]   # white noise std on the measured angles [deg]
  samples: 256           # Monte-Carlo samples of the uncertain arm below
  divergence:            # a rollout leaving these bounds (or non-finite) counts as diverged
    x_bound: [6.283, 6.283, 10000.0, 10000.0] # |q| [rad], |qdot| [rad/s]
    u_bound: 10000.0 # [N m]
  io_delay: 1            # computation delay of the loop [samples]: tau computed at t acts from t+1
  actuator:              # limits at the plant input of the predictive controllers (as in the paper)
    rate_limit: [15.0, 15.0]     # |tau(t) - tau(t-1)| [N m per sample] (at 10 the clipped
                                 # unconstrained NPGMV diverges, the constrained one does not)
    apply_to: [npgmv, npgmv_constrained]
    limited_copies: [pd]         # also run the PD with these limits, as pd_limited
    inform_controller: true      # predictive controllers are told the limited torque (anti-windup)
  mc_chunk: 64           # Monte-Carlo samples per batched call

plant:
  kind: two_link_arm
  params:                # Slotine & Li's arm (docs/algorithm.md §12); `de` in degrees
    m1: 1.0              # link 1 mass [kg]
    l1: 1.0              # link 1 length [m]
    me: 2.0              # link 2 + end effector mass [kg]
    de: 30.0             # end-effector mass offset angle [deg]
    I1: 0.12             # link 1 inertia [kg m^2]
    lc1: 0.5             # joint 1 to link 1 centre of mass [m]
    Ie: 0.25             # link 2 + end effector inertia [kg m^2]
    lce: 0.6             # joint 2 to link 2 centre of mass [m]
    d1: 0.0              # joint 1 viscous friction [N m s]
    d2: 0.0              # joint 2 viscous friction [N m s]
  uncertainty:           # distribution of the TRUE arm's parameters over samples; others stay nominal
    m1: {kind: uniform_frac, frac: 0.2}   # nominal * U[0.8, 1.2]
    me: {kind: uniform_frac, frac: 0.2}
    I1: {kind: uniform_frac, frac: 0.2}
    Ie: {kind: uniform_frac, frac: 0.2}
    d1: {kind: uniform, low: 0.0, high: 2.0}   # viscous friction [N m s]
    d2: {kind: uniform, low: 0.0, high: 2.0}
    # other kinds: {kind: normal, mean: null, std: 0.05}, {kind: lognormal, median: null,
    # sigma: 0.1}, {kind: choice, values: [0.5, 0.6], probs: null}, {kind: fixed, value: null}
    # (null = the nominal value)

controllers:
  pd:                    # the baseline "well-tuned PD" (best of a kp x kd grid on this scenario)
    type: pd
    kp: [200.0, 100.0]   # [N m / rad]
    kd: [20.0, 10.0]     # [N m s / rad]
    derivative: error    # differentiate e = r - q (or: measurement)
    derivative_filter: 0.0   # derivative filter time constant [s]; 0 = raw difference

  npgmv:                 # unconstrained NPGMV (the plant input is still rate limited: scenario.actuator)
    type: npgmv
    horizon: 40          # N: errors t+k .. t+k+N are predicted (0.4 s ahead)
    delay: 1             # k [samples] = scenario.io_delay (one sample of computation delay)
    beta: 1              # incremental control (Δu moves): integral action on the torque
    profile: [[1, 5], [4, 9]]    # 14 moves: one per sample for 5 samples, then one every 4
                                 # (covers N+1 = 41; null = a move every sample)
    scheduling: previous # frozen | previous | {iterate: 2}
    estimator: kalman    # kalman (reduced filter) | kalman_full | state
    discretisation: zoh  # the controller's model of the arm: zoh | euler
    relative_degree: auto    # docs/algorithm.md §9 re-parametrisation: auto = only with F0: auto (zoh 1, euler 2)
    weights:
      error: {num: [100.0], den: [1.0]}   # Pc = 100 (static) on e = r - q [rad], both joints
      pid_form: auto
      control:           # Fc = scale * (F0 + F1(z^-1)); F0: auto = PID-derived (docs/algorithm.md §9)
        F0: [0.0, 0.0]
        scale: 1.0
        dynamic: null    # F1 per joint as {num: [0, ...], den: [1, ...]} in z^-1
      lambda: 0.1        # move weights Lambda on Δtau: scalar, or one per move (14 here)
    noise:               # Kalman filter noise model; null = the scenario's values
      process_std: null          # [N m]
      measurement_std: null  # [deg]
    limits: {}           # no limits in the optimisation: unconstrained
    qp: {iters: 30, tol: 1.0e-8}
    solver: auto         # auto | special | cholesky | newton
    newton_iters: 20

  npgmv_constrained:     # the same controller, torque rate limits "taken account of directly" (QP)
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
      error: {num: [100.0], den: [1.0]}
      pid_form: auto
      control: {F0: [0.0, 0.0], scale: 1.0, dynamic: null}
      lambda: 0.1
    noise: {process_std: null, measurement_std: null}
    limits:
      u_min: null        # torque [N m]
      u_max: null
      du_min: [-15.0, -15.0]   # torque change per sample [N m] (= scenario.actuator.rate_limit)
      du_max: [15.0, 15.0]
      y_min: null        # predicted angle [deg] (soft)
      y_max: null
      soft_penalty: 10000.0
    qp: {iters: 30, tol: 1.0e-8}
    solver: auto
    newton_iters: 20

output:
  figures: true          # tracking (Fig. 6), torque zoom (Fig. 7), Monte-Carlo boxplots
  formats: [png]         # png | pdf | svg
  dpi: 150
  trajectories: true     # save the nominal time series (npz)

execution:               # where the Monte-Carlo rollouts run; results do not depend on it
  shard: false           # true (or `npgmv run --shard`): samples over all JAX devices
  host_devices: null     # CPU: split this host into N XLA devices (`--devices N`)
  distributed: null      # multi-host: {coordinator: "host0:1234", num_processes: 2, process_id: 0}
