# yaml-language-server: $schema=../schemas/study.schema.json
# Standing balance on a tilting platform (models/standing_balance.yaml, Peterka 2002 style):
# 30 s at 10 Hz, a PRBS tilt of +-1 degree (0.0175 rad) with clock 0.5 s, limits that keep
# the sway small (0.1 rad) and the tilt within +-2 degrees.
name: standing_balance
model: ../models/standing_balance.yaml
# the anthropometrics (J, h) are measured, as labs do: with them estimated too, the
# Cramer-Rao std under the PRBS is 441 % for h and 268 % for Kp (`oed fim`): unidentifiable
estimate: [Kp, Kd, W, tau, T_w]
experiment: {N: 300, T: 0.1, x0: zero}      # sensor noise: the model's (0.001 rad)
information: {criterion: T, scaling: relative}
baseline: {type: prbs, amplitude: 0.0175, clock_period: 5, register_bits: 6, seed: 1}
design:
  solver: dual
  input_limit: 0.035                         # rad (2 degrees)
  output_limits: {BS: 0.10, ankle: 0.10, u_h: 150.0}   # rad, rad, Nm
  autocorrelation: {beta: 0.1, gamma: 0.01, max_lag: 150}
  step_bound: 0.0025                         # rad per iteration: about 1/16 of the input limit, as the reference
  stop_rule: optimality
  optimality_tolerance: 1.0e-6
  stop_tolerance: 1.0e-3
  adaptive_step: true
  warm_start: linear
  max_step_bound: 0.0175                     # half the input limit, as the reference (4 of 8 Nm)
  multistart: 2
  max_iterations: 200
  qcqp_baseline: true
trials: {prelim_trials: 10, paper_trials: 10, monte_carlo: 200, seed: 2015, motor_noise: 0.0,
         multistarts: 3}
