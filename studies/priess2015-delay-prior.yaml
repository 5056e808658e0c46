# yaml-language-server: $schema=../schemas/study.schema.json
# The reference study (studies/priess2015.yaml) with a weak prior on the feedback delay and
# the muscle lag besides the measured stature: the model's nominal values with CVs of 25 %
# and 30 %, wider than the population's own spread (8 % and 12 %), and 50 Monte-Carlo
# trials per input.  On the reference subject the fits wander along a ridge of the gains,
# the delay and the lag; this prior holds them off it (docs/priors.md has the numbers).
name: priess2015-delay-prior
model: ../models/seated_balance.yaml
experiment:
  N: 300          # samples (30 s trial)
  T: 0.1          # sample time, s
  x0: zero        # subject at rest, upright
information:
  criterion: A    # A-optimal: minimize the sum of the relative Cramer-Rao variances
  scaling: relative   # dy/dln(theta): trace F^-1 = sum of squared coefficients of variation
  noise: total    # F = S^T Sigma_tot^-1 S: the sensor and the motor noise (the pem estimator's)
noise:
  sensor: 0.003   # sensor noise std on both angles, rad
  # Human motor noise inside the loop, added to the muscle input (the delayed command, the
  # model's motor_noise.signal), white: 0.2 Nm^2/Hz is 1 Nm RMS per 0.1 s sample held over
  # the sample.  An assumed order of magnitude for the torque-command noise of balance
  # control (the default of a published balance model, 10 Nm at 1 kHz, is the same
  # density), not a value measured on a subject.  At this subject it moves the angles by
  # about 0.005 rad (a1) and 0.006 rad (a2) RMS, about twice the 0.003 rad sensor noise.
  motor: {psd: 0.2, unit: Nm^2/Hz}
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
  output_margin: {a1: 0.02, a2: 0.02}   # rad: room below the stops on the nonlinear subject
                              # for the motor noise (1 Nm: ~0.005 rad RMS on a1) and theta_hat's error
  max_iterations: 60           # along the nonlinear a1 limit the design creeps: at this
                              # subject J moved by 1e-4 (relative) from iteration 40 to 129
  qcqp_baseline: false        # Ipopt on the same problem stands beside it in `make bench`
trials:
  prelim_trials: 10
  paper_trials: 10
  monte_carlo: 50
  seed: 2015
  # The virtual subject is not the prior: the first subject (seed 1) of the model's
  # population (models/seated_balance.yaml, section population: stature drawn, segments
  # from regression fractions of it, gains as multiples of the gravitational stiffness,
  # redrawn if slower than -0.2 1/s), taken as drawn, not picked:
  #   stature H 1.7805 m, position-gain factor P 1.103, rate-gain factor D 1.087
  #   K1 -365.37  K2 -502.33  K3 -96.021  K4 -139.78  (Nm/rad, Nms/rad)
  #   J1 2.7424  J2 2.1471 (kg m^2)  l1 0.10294  l12 0.25465  l2 0.31197 (m)
  #   tau 0.07543  T_w 0.09807 (s)
  # (slowest closed-loop pole -1.29 1/s; under the PRBS a1 peaks at 0.218 rad without motor
  # noise).  The fits start at the nominal (the lab's literature prior), never at this truth.
  truth: {draw: {seed: 1}}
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
# The prior the robust designs (design.robust, oed population) serve: 10 draws of the model's
# population (seed 7; the truth is its seed 1, `oed population` draws its subjects with
# trials.seed 2015).  The study's own design stays local (no design.robust).
# safety: the robust designs also keep 200 further draws of the population (seed 8) inside
# the limits, by constraint generation (oed/design/safety.py), up to 4 of them (level 0.98).
prior:
  seed: 7
  samples: 10
  safety: {samples: 200, seed: 8, level: 0.98}
# What the lab knows before the experiment: it measured the subject's stature, 1.78 m to 1 cm
# (the virtual subject's is 1.7805 m).  Through the population's regressions the
# segment lengths and inertias get a Gaussian prior (their residual scatter: 4 % on the
# lengths, 10 % on the inertias); the estimators are maximum a posteriori and the design's
# information is F_prior + F(u).
lab_prior:
  measured:
    H: {value: 1.78, std: 0.01}   # m
  values:                         # stated, not measured: the nominal values, held weakly
    tau: {value: 0.08, cv: 0.25}  # s, feedback delay
    T_w: {value: 0.10, cv: 0.30}  # s, muscle lag
lab_baselines:           # the labs' own perturbations, scored beside the PRBS and u*
  prts:                  # Peterka-style pseudo-random ternary sequence, levels {-a, 0, +a}
    clock_period: 4      # samples per state (0.4 s)
    register_digits: 4   # 3^4 - 1 = 80 states per period
    seed: 1
  multisine:             # equal-amplitude lines, Schroeder phases + crest-factor iterations
    band: [0.03, 2.0]    # Hz: lines 1..60 of 1/(N T) = 1/30 Hz
    crest_iterations: 200
estimator: pem           # the nonlinear closed loop's trajectory, corrected by the Kalman filter
                         # of the sensor and motor noise (the prelim estimates the motor noise)
estimation:
  # `compare: [linear]` would also fit every trial with the linearized model (twice the
  # fitting time of `make all`); studies/priess2015-nominal.yaml keeps that comparison.
  # One integrating-factor RK4 step per 0.1 s sample (the library default is 2): the
  # nonlinear fit costs 27 % less CPU (0.86 -> 0.63 s). Measured at this subject on the
  # four inputs: the predicted angles differ from a 4-substep reference by 0.6-1.6e-5 rad
  # (2 substeps: 1e-6), 0.5 % of the 0.003 rad sensor noise; the Cramer-Rao variances by
  # at most 5.6e-4 (relative); on 20 trials per input the estimates moved by at most
  # 1.3 % of their standard deviation (median 0.1 %), their variances by at most 0.3 %
  # (the 200-trial variances' own sampling error is ~10 %).
  substeps: 1
robot:
  rate: 1000             # Hz: design/robot_input.csv holds u* at this rate (zero-order hold)
recordings:              # how `oed fit --data FILE.c3d` maps the file's analog channels
  c3d:
    channels:
      a1: {label: SeatAngle, unit: deg}
      a2: {label: TrunkAngle, unit: deg}
      u: {label: SeatTorque, unit: N.m}
    resample: true       # decimate an analog rate that is a multiple of 1/T
