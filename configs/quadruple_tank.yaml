# Johansson's quadruple-tank process at its two published operating points (K. H. Johansson,
# IEEE Trans. Control Systems Technology 8(3), 2000): minimum-phase P- and non-minimum-phase P+.
#
#   npgmv run configs/quadruple_tank.yaml
#
# Two pumps (0..10 V) feed four tanks; the two lower levels are controlled. Every controller runs
# at both operating points (`variants`), results keyed `<controller>@P-` / `@P+`:
#   pi                  decentralised PI, Johansson's published tunings (converted to V/cm)
#   gpc                 NPGMV with zero control weighting (= GPC), N = 59, move blocking
#   npgmv               NPGMV with a static control weighting and the pump saturation as W1
#                       (general form, Newton)
#   npgmv_constrained   the same weights, W1 = I, pump limits and a level limit in the QP
#   mv_n0, npgmv_n0     N = 0 laws without integral action (beta = 0): zero weighting
#                       (minimum-variance-like) and a control weighting; the paper's §6
#                       condition (90) predicts which is stable at P+ (metrics.json: stability)
#
# Units: levels cm, voltages V, time s. Signals in the loop are deviations from the operating
# point; the reference below is relative to it (`relative: true`), tables show absolute levels.

kind: run
name: quadruple_tank
description: >-
  Quadruple tank at P- and P+: decentralised PI vs GPC vs NPGMV (with pump saturation model) vs
  constrained NPGMV, and the N = 0 stability condition at the non-minimum-phase point.
seed: 0
precision: float64

variants:
  P-: {plant.params.operating_point: P-}
  P+:
    plant.params.operating_point: P+
    # Johansson's P+ PI (K = 1.5, -0.12 V/V; Ti = 110, 220 s) times kc = 0.5 V/cm
    controllers.pi.kp: [0.75, -0.06]
    controllers.pi.ki: [0.0068182, -0.00027273]

scenario:
  Ts: 5.0                # sample time [s] (the time constants are 23 .. 92 s)
  duration: 1500.0       # [s] (300 samples)
  substeps: 5            # RK4 substeps per sample
  reference:
    kind: waypoints
    relative: true       # changes from the operating levels [cm]
    waypoints:
      - [[0.0, 0.0], [100.0, 1.0]]                 # h1: +1 cm at 100 s
      - [[0.0, 0.0], [800.0, 1.0]]                 # h2: +1 cm at 800 s
    interpolation: step
    smoothing: 20.0      # [s]
  disturbance:           # coloured disturbance on the pump voltages [V]
    std: [0.03, 0.03]
    pole: 0.95
  measurement_noise: [0.02, 0.02]   # [cm]
  samples: 1
  io_delay: 1            # one sample of computation delay
  divergence:
    u_bound: 50.0        # a commanded voltage change beyond 50 V (5x the pump range) is a
                         # runaway law, even though the pumps clip it
  actuator:              # the pumps' range at every controller's plant input
    u_min: [0.0, 0.0]    # [V]
    u_max: [10.0, 10.0]
    apply_to: [pi, gpc, npgmv, npgmv_constrained, mv_n0, npgmv_n0]
    inform_controller: true
  mc_chunk: 32

plant:
  kind: quadruple_tank
  params:
    operating_point: P-  # overridden per variant
    saturation: smooth   # the controllers' W1 (the true pumps clip exactly at 0 and 10 V)

controllers:
  pi:                    # Johansson's P- PI: K = 3.0, 2.7 V/V, Ti = 30, 40 s; times kc = 0.5 V/cm
    type: pid
    kp: [1.5, 1.35]      # [V/cm]
    ki: [0.05, 0.03375]  # kp / Ti [V/(cm s)]

  gpc:                   # NPGMV with F0 = 0 and W1 = I: exactly GPC
    type: npgmv
    horizon: 59          # 300 s ahead
    beta: 1
    profile: [[1, 4], [4, 4], [8, 5]]   # 13 moves covering N + 1 = 60 samples
    input_model: identity
    weights:
      error: {num: [1.0]}
      control: {F0: [0.0, 0.0]}
      lambda: 1.0
    solver: gpc

  npgmv:                 # control weighting F0 and the pump saturation as W1 (Newton)
    type: npgmv
    horizon: 59
    beta: 1
    profile: [[1, 4], [4, 4], [8, 5]]
    input_model: plant
    weights:
      error: {num: [1.0]}
      control: {F0: [2.0, 2.0]}
      lambda: 1.0
    newton_iters: 8

  npgmv_constrained:     # the same weights; pumps and a level limit in the QP (W1 = I)
    type: npgmv
    horizon: 59
    beta: 1
    profile: [[1, 4], [4, 4], [8, 5]]
    input_model: identity
    weights:
      error: {num: [1.0]}
      control: {F0: [2.0, 2.0]}
      lambda: 1.0
    limits:
      u_min: [0.0, 0.0]          # pump voltages [V]
      u_max: [10.0, 10.0]
      y_max: [1.02, 1.02]        # levels at most 1.02 cm above the operating levels (soft):
      y_relative: true           # no overshoot of the +1 cm steps
      soft_penalty: 1000.0
    qp: {iters: 30, tol: 1.0e-8}

  mv_n0:                 # N = 0, zero weighting: minimum-variance-like
    type: npgmv
    horizon: 0
    beta: 0
    relative_degree: 1   # expose the through term of the ZOH model (E0 = 0)
    input_model: identity
    weights:
      error: {num: [1.0]}
      control: {F0: [0.0, 0.0]}
      lambda: 0.0

  npgmv_n0:              # N = 0 with a control weighting
    type: npgmv
    horizon: 0
    beta: 0
    relative_degree: 1
    input_model: identity
    weights:
      error: {num: [1.0]}
      control: {F0: [2.0, 2.0]}
      lambda: 0.0

output:
  figures: true
  formats: [png]
  dpi: 120
  trajectories: true
  stability: n0          # the N = 0 condition (90); full: also every frozen-loop spectral radius (+2 min)
