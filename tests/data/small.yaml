# A small, fast study for the tests (N = 60): same model and limits as the reference.
name: small
model: ../../models/seated_balance.yaml
experiment: {N: 60, T: 0.1, x0: zero, sigma: 0.003}
information: {criterion: T, scaling: relative}
baseline: {type: prbs, amplitude: 6.0, clock_period: 3, register_bits: 5, seed: 7}
design:
  solver: qpoases
  input_limit: 8.0
  output_limits: {a1: 0.26, a2: 0.26, delta: 0.5, u_h: 60.0}
  autocorrelation: {beta: 0.1, gamma: 0.01, max_lag: 30}
  step_bound: 0.5
  stop_rule: relative_change   # the paper's setting: E_stop on the change of J, fixed bound
  adaptive_step: false
  stop_tolerance: 1.0e-3
  max_iterations: 60
  qcqp_baseline: true
trials: {prelim_trials: 4, paper_trials: 4, monte_carlo: 20, seed: 11, motor_noise: 0.0, multistarts: 2}
lab_baselines:
  prts: {clock_period: 3, register_digits: 3, seed: 1}
  multisine: {band: [0.1, 2.0], crest_iterations: 100}
estimator: nonlinear
estimation: {compare: [linear]}   # the trials fit each trial with both
robot: {rate: 1000}
recordings:
  c3d:
    channels:
      a1: {label: SeatAngle, unit: rad}
      a2: {label: TrunkAngle, unit: rad}
      u: {label: SeatTorque, unit: N.m}
    resample: true
