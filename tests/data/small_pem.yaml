# The small study (N = 60) with motor noise: the pem estimator, the A criterion of the
# full-noise information (the reference study's setting), for the pipeline's tests.
name: small_pem
model: ../../models/seated_balance.yaml
experiment: {N: 60, T: 0.1, x0: zero}
information: {criterion: A, scaling: relative, noise: total}
noise:
  sensor: 0.003
  motor: {psd: 0.2, unit: Nm^2/Hz}
baseline: {type: prbs, amplitude: 6.0, clock_period: 3, register_bits: 5, seed: 7}
design:
  solver: dual
  input_limit: 8.0
  output_limits: {a1: 0.26, a2: 0.26, delta: 0.5, u_h: 60.0}
  output_margin: {a1: 0.02, a2: 0.02}
  autocorrelation: {beta: 0.1, gamma: 0.01, max_lag: 30}
  step_bound: 0.5
  stop_rule: optimality
  stop_tolerance: 1.0e-3
  adaptive_step: true
  max_iterations: 40
  qcqp_baseline: false
trials: {prelim_trials: 4, paper_trials: 2, monte_carlo: 4, seed: 11, multistarts: 1}
estimator: pem
estimation: {substeps: 1}
