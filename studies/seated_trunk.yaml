# yaml-language-server: $schema=../schemas/study.schema.json
# The one-segment seated trunk (models/seated_trunk.yaml) on the robotic seat: the reference
# study's experiment (30 s at 10 Hz, a PRBS of clock 0.5 s, the paper's design settings)
# with limits for this model: the seat angle kept 0.06 rad inside its 0.26 rad stops.
name: seated_trunk
model: ../models/seated_trunk.yaml
# the anthropometrics (J, l) are measured, as labs do: with them estimated too, the
# Cramer-Rao std under the PRBS is 509 % for J and 187 % for l (`oed fim`): unidentifiable
estimate: [Kp, Kd, tau, T_w]
experiment: {N: 300, T: 0.1, x0: zero}      # sensor noise: the model's (0.003 rad)
information: {criterion: T, scaling: relative}
baseline: {type: prbs, amplitude: 8.0, clock_period: 5, register_bits: 6, seed: 1}
design:
  solver: dual
  input_limit: 12.0                          # Nm
  output_limits: {a: 0.20, u_h: 60.0}        # rad, Nm
  autocorrelation: {beta: 0.1, gamma: 0.01, max_lag: 150}
  step_bound: 0.5
  stop_rule: optimality
  optimality_tolerance: 1.0e-6
  stop_tolerance: 1.0e-3
  adaptive_step: true
  warm_start: linear
  max_step_bound: 4.0
  multistart: 2
  max_iterations: 200
  qcqp_baseline: true
trials: {prelim_trials: 10, paper_trials: 10, monte_carlo: 200, seed: 2015, motor_noise: 0.0,
         multistarts: 3}
