# The reference study: the case study of Priess et al. 2015 (J. Dyn. Sys., Meas., Control),
# with the numbers its supplement holds pinned in shared/spec/study-priess2015.md.
name: priess2015
model: ../models/seated_balance.yaml
experiment:
  N: 300          # samples (30 s trial)
  T: 0.1          # sample time, s
  x0: zero        # subject at rest, upright
  sigma: 0.003    # sensor noise std on both angles, rad
information:
  criterion: T    # T-optimal: maximize trace F (the paper's case)
  scaling: relative   # dy/dln(theta); `none` is the paper-literal raw scaling
baseline:
  type: prbs
  amplitude: 6.0      # Nm
  clock_period: 5     # samples (0.5 s)
  register_bits: 6    # maximum-length LFSR of period 63 clocks
  seed: 1             # initial register state (nonzero)
design:
  solver: dual        # dual | highs | daqp | qpoases | osqp
  input_limit: 8.0    # |u_k| <= 8 Nm
  output_limits: {a1: 0.26, a2: 0.26, delta: 0.5, u_h: 60.0}   # rad, rad, rad, Nm
  autocorrelation: {beta: 0.1, gamma: 0.01, max_lag: 150}
  step_bound: 0.5     # |u - u_bar|_inf <= 0.5 Nm per iteration
  stop_rule: optimality       # optimality | relative_change (the paper's E_stop rule)
  optimality_tolerance: 1.0e-6   # stop when the QP predicts < 1e-6 |J| at the 0.5 Nm bound
  stop_tolerance: 1.0e-3      # E_stop of stop_rule: relative_change
  adaptive_step: true         # double the bound after full steps (up to max_step_bound)
  max_step_bound: 4.0         # Nm
  multistart: 1               # k > 1: also k-1 re-seeded PRBSs, in parallel (best kept)
  max_iterations: 200
  qcqp_baseline: true
trials:
  prelim_trials: 10
  paper_trials: 10
  monte_carlo: 200
  seed: 2015
  motor_noise: 0.0
  multistarts: 3
