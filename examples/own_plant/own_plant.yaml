# A user plant from its own file (examples/own_plant/plant.py), no edit to the package:
#
#   npgmv run examples/own_plant/own_plant.yaml
#
# PI against NPGMV on two cascaded tanks; level of tank 2 [cm], pump voltage [V].

kind: run
name: own_plant
description: "Two cascaded tanks (a user plant): PI vs NPGMV on level steps."
seed: 0
precision: float64

plant:
  kind: python
  factory: "plant.py:make_plant"     # relative to this file
  params: {level: 10.0}
  uncertainty:                       # used with --samples S > 1
    a1: {kind: uniform_frac, frac: 0.1}
    k: {kind: uniform_frac, frac: 0.1}

scenario:
  Ts: 2.0
  duration: 400.0
  substeps: 4
  reference:
    kind: waypoints
    relative: true                   # changes from the operating level [cm]
    waypoints: [[[0.0, 0.0], [20.0, 2.0], [200.0, -1.0]]]
    smoothing: 10.0
  disturbance: {std: 0.05, pole: 0.9}   # on the pump voltage [V]
  measurement_noise: 0.02               # [cm]
  io_delay: 1
  actuator:
    u_min: 0.0                          # the pump's range [V]
    u_max: 10.0
    apply_to: [pi, npgmv]

controllers:
  pi:
    type: pid
    kp: 1.0                           # [V/cm]
    ki: 0.02                          # [V/(cm s)]
  npgmv:
    type: npgmv
    horizon: 20
    beta: 1
    profile: [[1, 5], [4, 4]]         # 9 moves over N + 1 = 21 samples
    weights:
      error: {num: [1.0]}
      control: {F0: 0.5}
      lambda: 0.5

output: {figures: true, trajectories: true}
