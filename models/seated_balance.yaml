# yaml-language-server: $schema=../schemas/model.schema.json
# Seated balance on a backdrivable robotic seat: the model of Priess et al. 2015 (Fig. 3),
# with the conventions stated in docs/seated-balance.md.
# Nominal values: physiologically plausible choices for a 75 kg, 1.75 m adult, not values
# from the paper (which defers its numbers to an unpublished supplement): Winter-style
# anthropometric tables (upper body above L4 about 0.55 of the body mass), standing-balance
# fits (feedback delay about 0.1 s, muscle activation about 0.06 s per pole), and the paper
# itself (seat stops at +-0.26 rad; a 6 Nm PRBS brings the seat close to the stops).
name: seated_balance
description: two-segment seated body (lower body + seat, upper body above L4) on the robot's spring-damper
input: {name: u, unit: Nm, description: disturbance torque of the robot at the pivot}
coordinates:
  a1: {unit: rad, description: lower body + seat angle from vertical}
  a2: {unit: rad, description: upper body angle from vertical}
parameters:
  # fixed
  g:   {value: 9.81,  unit: m/s^2}
  M1:  {value: 40.0,  unit: kg}
  M2:  {value: 40.0,  unit: kg}
  k_h: {value: 100.0, unit: Nm/rad}
  c_h: {value: 10.0,  unit: Nms/rad}
  k_r: {value: 100.0, unit: Nm/rad}
  c_r: {value: 20.0,  unit: Nms/rad}
  # estimable theta, in the order of the paper's Table 1
  K1:  {nominal: -330.0, lower: -1000.0, upper: -50.0, unit: Nm/rad}
  K2:  {nominal: -430.0, lower: -1500.0, upper: -50.0, unit: Nm/rad}
  K3:  {nominal: -85.0,  lower: -400.0,  upper: -5.0,  unit: Nms/rad}
  K4:  {nominal: -125.0, lower: -500.0,  upper: -5.0,  unit: Nms/rad}
  J1:  {nominal: 2.5,    lower: 0.5,     upper: 8.0,   unit: kg m^2}
  J2:  {nominal: 2.0,    lower: 0.5,     upper: 8.0,   unit: kg m^2}
  l1:  {nominal: 0.10,   lower: 0.02,    upper: 0.30,  unit: m}
  l12: {nominal: 0.25,   lower: 0.10,    upper: 0.50,  unit: m}
  l2:  {nominal: 0.30,   lower: 0.10,    upper: 0.60,  unit: m}
  tau: {nominal: 0.08,   lower: 0.02,    upper: 0.20,  unit: s}
  T_w: {nominal: 0.10,   lower: 0.02,    upper: 0.40,  unit: s}
mechanics:
  kinetic: >-
    0.5*(J1 + M1*l1^2)*da1^2 + 0.5*J2*da2^2
    + 0.5*M2*(l12^2*da1^2 + l2^2*da2^2 + 2*l12*l2*cos(a1 - a2)*da1*da2)
  potential: g*((M1*l1 + M2*l12)*cos(a1) + M2*l2*cos(a2))
  definitions:
    tau_L4: u_h - k_h*(a2 - a1) - c_h*(da2 - da1)     # torque at L4 (human + passive)
  forces:                                             # generalized forces (virtual work)
    a1: u_r - tau_L4
    a2: tau_L4
loop:
  - {name: robot, type: spring_damper, input: u, angle: a1, stiffness: k_r, damping: c_r, output: u_r}
  - {name: human_gains, type: gain, gains: {a1: K1, a2: K2, da1: K3, da2: K4}, output: v}
  - {name: delay, type: delay, input: v, time: tau, pade_order: 5, output: v_delayed}
  - {name: muscle, type: lag, input: v_delayed, time_constant: T_w, output: u_h}
outputs:
  a1:    {expression: a1, unit: rad, measured: true, noise: 0.003, stops: 0.26}
  a2:    {expression: a2, unit: rad, measured: true, noise: 0.003}
  delta: {expression: a2 - a1, unit: rad}
  u_h:   {expression: u_h, unit: Nm}
motor_noise: {signal: v_delayed, unit: Nm, description: efferent torque-command noise after the sensory delay}
# The subjects a lab meets (the population of oed.population): stature drawn, segments from
# regression fractions of it, gains as multiples of the gravitational stiffness they overcome.
#  - Stature H: log-normal, median 1.75 m, CV 5 % (adults of both sexes; within one sex
#    about 4 %).  The segment masses M1, M2 are fixed parameters of this model (a lab weighs
#    its subject), so the population is one of subjects of this mass.
#  - Lengths: fractions of stature, chosen so that the median subject is the nominal
#    (l1 = 0.0571 H, l12 = 0.143 H, l2 = 0.171 H; for comparison de Leva 1996, J Biomech
#    29:1223, and Winter, Biomechanics and Motor Control of Human Movement, Table 4.1, put
#    the head-arms-trunk centre of mass at 0.626 of the hip-to-shoulder length, about 0.18 H
#    above the hip), each with a 4 % residual (assumed: the scatter of segment lengths about
#    a stature regression).
#  - Inertias: M (k H)^2 with radius-of-gyration fractions k (0.143 for the lower body and
#    seat about the pivot, 0.128 for the upper body about its centre of mass), 10 % residual.
#  - Gains: each a log-normal multiple of the gravitational stiffness it must overcome, centred
#    on the nominal ratio (K1, K3 on the whole body's g (M1 l1 + M2 (l12 + l2)) about the
#    pivot, K2, K4 on the upper body's M2 g l2).  A subject's position gains share a factor
#    P and its rate gains a factor D (CV 12 % each, correlated 0.5: a stiffer subject also
#    damps more), each gain a further 2 % of its own.  The 20-30 % between-subject CV of
#    balance gains includes body size; normalized by the stiffness m g h the spread is
#    smaller (Kp / (m g h) 1.33-1.55 across the fits of Pasma et al. 2017, Front Comput
#    Neurosci 11:99 and JNER 14:97).  The 12 % is an assumption, and so is the small
#    residual: this model's gains are stable only in a narrow pattern (one gain alone
#    15 % off its nominal ratio to the others can make the seat swing past its stops
#    under the 6 Nm PRBS), and real subjects sit upright through it.
#  - Delay: CV 8 %, muscle lag: CV 12 % (assumed, within the 10-20 % spread of fitted delays).
#  - A draw whose slowest closed-loop pole is slower than -0.2 1/s (a subject near falling)
#    is redrawn.
population:
  description: adults of 1.75 m median stature, the segment masses weighed
  quantities:
    H: {median: 1.75, cv: 0.05, unit: m, description: stature}
    P: {median: 1.0, cv: 0.12, description: position-gain factor (of the stiffness ratio)}
    D: {median: 1.0, cv: 0.12, description: rate-gain factor (of the stiffness ratio)}
  correlation: {P: {D: 0.5}}
  parameters:
    l1:  {value: 0.05714*H, cv: 0.04}
    l12: {value: 0.14286*H, cv: 0.04}
    l2:  {value: 0.17143*H, cv: 0.04}
    J1:  {value: M1*(0.14286*H)^2, cv: 0.10}
    J2:  {value: M2*(0.12778*H)^2, cv: 0.10}
    K1:  {scale: P*g*(M1*l1 + M2*(l12 + l2)), cv: 0.02}
    K2:  {scale: P*M2*g*l2, cv: 0.02}
    K3:  {scale: D*g*(M1*l1 + M2*(l12 + l2)), cv: 0.02}
    K4:  {scale: D*M2*g*l2, cv: 0.02}
    tau: {scale: 1, cv: 0.08}
    T_w: {scale: 1, cv: 0.12}
  stability_margin: 0.2
