# A small study of the two-segment standing model pushed at the pelvis
# (tests/data/standing_pelvis.yaml): 6 s at 10 Hz, a 15 N PRBS push, the D criterion,
# limits that keep the sway within a few degrees.  The tests run every QP backend and
# criterion on it.
name: standing_pelvis
model: standing_pelvis.yaml
experiment: {N: 60, T: 0.1, x0: zero}        # sensor noise: the model's (0.002 rad)
information: {criterion: D, scaling: relative}
baseline: {type: prbs, amplitude: 15.0, clock_period: 3, register_bits: 5, seed: 3}
design:
  solver: dual
  input_limit: 30.0                           # N
  output_limits: {a1: 0.12, a2: 0.15, hip: 0.2, u_a: 200.0, u_p: 40.0}   # rad, rad, rad, Nm, Nm
  autocorrelation: {beta: 0.1, gamma: 0.01, max_lag: 30}
  step_bound: 2.0                             # N per iteration
  stop_rule: optimality
  optimality_tolerance: 1.0e-6
  stop_tolerance: 1.0e-3
  adaptive_step: true
  max_step_bound: 15.0
  max_iterations: 60
  qcqp_baseline: false
trials: {prelim_trials: 4, paper_trials: 4, monte_carlo: 20, seed: 5, motor_noise: 0.0}
