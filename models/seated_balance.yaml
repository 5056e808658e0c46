# yaml-language-server: $schema=../schemas/model.schema.json
# Seated balance on a backdrivable robotic seat: the model of Priess et al. 2015 (Fig. 3),
# with the conventions pinned in ../shared/spec/seated-balance-model.md.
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
