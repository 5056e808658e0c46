# yaml-language-server: $schema=../schemas/study.schema.json
# The paper's reproduction: the case study of Priess et al. 2015 (J. Dyn. Sys., Meas.,
# Control; the numbers its supplement leaves open are stated in docs/seated-balance.md),
# with the nominal subject and no motor noise. Identical to studies/priess2015.yaml (the
# reference study) but for trials.truth and trials.motor_noise, so that the paper's
# reproduction stays comparable.
name: priess2015-nominal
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
  warm_start: linear          # first the design on the linear limits, scaled into the nonlinear ones
  max_step_bound: 4.0         # Nm
  multistart: 2               # the PRBS and a re-seeded PRBS, in parallel (best kept)
  output_margin: {a1: 0.005, a2: 0.005}   # rad: room below the stops on the nonlinear subject
                              # for theta_hat's error (the design's theta is not the subject)
  max_iterations: 200
  qcqp_baseline: false        # Ipopt on the same problem stands beside it in `make bench`
trials:
  prelim_trials: 10
  paper_trials: 10
  monte_carlo: 200
  seed: 2015
  truth: nominal      # the virtual subject is the model's nominal (the fits still start there)
  motor_noise: 0.0    # no motor noise: the paper's setting
  multistarts: 1      # one start per fit, at theta_hat (the fits are cheap to start well)
  published:          # compared in the variance table (its "paper ratio" column)
    source: the paper's Table 1 (measured on a real subject, 10 trials each)
    variances:        # name: [variance under the PRBS, variance under u*]
      K1: [2727, 2238]
      K2: [2374, 496.6]
      K3: [53060, 5840]
      K4: [16210, 1238]
      J1: [1.031, 0.2304]
      J2: [0.228, 0.298]
      l1: [0.0007639, 0.0005456]
      l12: [0.0008781, 0.001225]
      l2: [0.004951, 0.0009266]
      tau: [0.0004225, 0.000375]
      T_w: [0.005771, 0.0004575]
lab_baselines:           # the labs' own perturbations, scored beside the PRBS and u*
  prts:                  # Peterka-style pseudo-random ternary sequence, levels {-a, 0, +a}
    clock_period: 4      # samples per state (0.4 s)
    register_digits: 4   # 3^4 - 1 = 80 states per period
    seed: 1
  multisine:             # equal-amplitude lines, Schroeder phases + crest-factor iterations
    band: [0.03, 2.0]    # Hz: lines 1..60 of 1/(N T) = 1/30 Hz
    crest_iterations: 200
estimator: nonlinear     # the fits predict with the model's nonlinear closed loop
estimation:
  compare: [linear]      # the trials also fit every trial with the linearized model
robot:
  rate: 1000             # Hz: design/robot_input.csv holds u* at this rate (zero-order hold)
recordings:              # how `oed fit --data FILE.c3d` maps the file's analog channels
  c3d:
    channels:
      a1: {label: SeatAngle, unit: deg}
      a2: {label: TrunkAngle, unit: deg}
      u: {label: SeatTorque, unit: N.m}
    resample: true       # decimate an analog rate that is a multiple of 1/T
