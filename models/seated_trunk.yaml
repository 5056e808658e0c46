# yaml-language-server: $schema=../schemas/model.schema.json
# One-segment seated trunk on the robotic seat: the seat, the pelvis and the trunk move as one
# inverted pendulum about the robot's pivot, on the robot's virtual spring-damper; the
# subject's balance control is PD feedback of the trunk angle through a sensory delay and a
# muscle lag (the lumped reduction of models/seated_balance.yaml when the lumbar joint is
# stiff: the seated-trunk models of Goodworth & Peterka 2009 and Reeves et al. 2006 lump
# the trunk likewise).  The corrective torque u_h acts about the pivot (through the legs on
# the footrest and the hip muscles: the net torque of the subject on the seat-trunk body).
# Orders of magnitude: trunk + head + arms + pelvis about 0.6 of a 75 kg adult's body mass
# (Winter-style tables, here 45 kg), its centre of mass about 0.25 m above the seat pivot,
# its own moment of inertia about 2 kg m^2; feedback gains of seated-trunk fits of the order
# of the gravity stiffness m g l (~110 Nm/rad) and above (Goodworth & Peterka 2009: about
# 1.5-3 m g l), sensory delay about 0.1 s, muscle activation about 0.05-0.1 s.  The robot's
# spring-damper is the one of the seated-balance study.
name: seated_trunk
description: one-segment seated trunk (seat + pelvis + trunk) on the robot's spring-damper
input: {name: u, unit: Nm, description: disturbance torque of the robot at the pivot}
coordinates:
  a: {unit: rad, description: seat + trunk angle from vertical}
parameters:
  g:   {value: 9.81,  unit: m/s^2}
  m:   {value: 45.0,  unit: kg, description: "mass of the seat-side body: pelvis, trunk, head, arms"}
  k_r: {value: 100.0, unit: Nm/rad, description: robot virtual spring}
  c_r: {value: 20.0,  unit: Nms/rad, description: robot virtual damper}
  Kp:  {nominal: -150.0, lower: -1000.0, upper: -20.0, unit: Nm/rad, description: proportional gain}
  Kd:  {nominal: -40.0,  lower: -300.0,  upper: -2.0,  unit: Nms/rad, description: derivative gain}
  J:   {nominal: 2.0,    lower: 0.5,     upper: 8.0,   unit: kg m^2, description: moment of inertia about the centre of mass}
  l:   {nominal: 0.25,   lower: 0.10,    upper: 0.50,  unit: m, description: centre of mass above the pivot}
  tau: {nominal: 0.08,   lower: 0.02,    upper: 0.20,  unit: s, description: sensory feedback delay}
  T_w: {nominal: 0.08,   lower: 0.02,    upper: 0.40,  unit: s, description: muscle activation time constant}
mechanics:
  kinetic: 0.5*(J + m*l^2)*da^2
  potential: m*g*l*cos(a)
  forces:
    a: u_r + u_h
loop:
  - {name: robot, type: spring_damper, input: u, angle: a, stiffness: k_r, damping: c_r, output: u_r}
  - {name: pd, type: gain, gains: {a: Kp, da: Kd}, output: v}
  - {name: delay, type: delay, input: v, time: tau, pade_order: 5, output: v_delayed}
  - {name: muscle, type: lag, input: v_delayed, time_constant: T_w, output: u_h}
outputs:
  a:   {expression: a, unit: rad, measured: true, noise: 0.003, stops: 0.26}
  u_h: {expression: u_h, unit: Nm}
motor_noise: {signal: v_delayed, unit: Nm, description: efferent torque-command noise after the delay}
