# yaml-language-server: $schema=../schemas/model.schema.json
# Standing balance on a tilting support surface, in the style of Peterka (2002, J.
# Neurophysiol. 88:1097): the body is an inverted pendulum about the ankles; the platform
# tilts about the ankle axis by the designed angle FS (the input), so the pivot does not
# move and the tilt acts through the ankle: passive ankle stiffness and damping on the
# body-to-foot angle, and the sensory error e = BS - W FS, W the proprioceptive weight (the
# body-in-space sense gets weight 1 - W).  The active ankle torque is PD feedback of e (the
# derivative term on the sway velocity, as the tilt is held piecewise constant) through a
# sensory delay and a muscle lag.
# Orders of magnitude (Peterka 2002, Table 1 and Fig. 7; Winter-style tables): body above the
# ankles about 70 kg with its centre of mass 0.9 m above the ankle (m g h ~ 620 Nm/rad), a
# moment of inertia about the ankle about 66 kg m^2; active stiffness about 1.3-1.5 m g h,
# damping about 0.3-0.4 of the stiffness times 1 s, total delay about 0.15-0.2 s, passive
# stiffness about 0.15 m g h, proprioceptive weight 0.5-0.9 at small tilts; muscle
# activation about 0.05 s.
name: standing_balance
description: single inverted pendulum about the ankles on a support surface tilting about the ankle axis
input: {name: tilt, unit: rad, description: support-surface tilt angle FS}
coordinates:
  BS: {unit: rad, description: body sway angle from vertical}
parameters:
  g:   {value: 9.81,  unit: m/s^2}
  m:   {value: 70.0,  unit: kg, description: body mass above the ankles}
  k_p: {value: 90.0,  unit: Nm/rad, description: passive ankle stiffness}
  c_p: {value: 20.0,  unit: Nms/rad, description: passive ankle damping}
  Kp:  {nominal: -850.0, lower: -2500.0, upper: -100.0, unit: Nm/rad, description: active stiffness}
  Kd:  {nominal: -280.0, lower: -1000.0, upper: -10.0,  unit: Nms/rad, description: active damping}
  W:   {nominal: 0.7,    lower: 0.05,    upper: 1.5,    unit: "", description: proprioceptive weight}
  J:   {nominal: 66.0,   lower: 30.0,    upper: 120.0,  unit: kg m^2, description: moment of inertia about the ankle}
  h:   {nominal: 0.90,   lower: 0.60,    upper: 1.20,   unit: m, description: centre of mass above the ankle}
  tau: {nominal: 0.15,   lower: 0.05,    upper: 0.30,   unit: s, description: sensory feedback delay}
  T_w: {nominal: 0.05,   lower: 0.01,    upper: 0.30,   unit: s, description: muscle activation time constant}
mechanics:
  kinetic: 0.5*J*dBS^2
  potential: m*g*h*cos(BS)
  definitions:
    ankle_passive: -k_p*(BS - tilt) - c_p*dBS
  forces:
    BS: ankle_passive + u_h
loop:
  - {name: sensing, type: static, expression: BS - W*tilt, output: e}
  - {name: pd, type: gain, gains: {e: Kp, dBS: Kd}, output: v}
  - {name: delay, type: delay, input: v, time: tau, pade_order: 5, output: v_delayed}
  - {name: muscle, type: lag, input: v_delayed, time_constant: T_w, output: u_h}
outputs:
  BS:    {expression: BS, unit: rad, measured: true, noise: 0.001}
  ankle: {expression: BS - tilt, unit: rad, description: body-to-foot (ankle) angle}
  u_h:   {expression: u_h, unit: Nm, description: active ankle torque}
motor_noise: {signal: v_delayed, unit: Nm, description: efferent torque-command noise after the delay}
# The subjects a lab meets (the population of oed.population), the mass m weighed (fixed):
#  - stature H: median 1.75 m, CV 5 %; centre of mass above the ankle 0.514 H (Winter's
#    tables put the whole-body centre of mass at about 0.55 H above the floor, the ankle
#    axis at about 0.04 H), 3 % residual; inertia about the ankle m (0.555 H)^2, 5 % residual;
#  - Kp and Kd as multiples of the gravitational stiffness m g h, centred on the nominal
#    ratios (Kp / (m g h) = 1.38 at the nominal, within the 1.33-1.55 of Pasma et al. 2017,
#    Front Comput Neurosci 11:99 and JNER 14:97), through a stiffness factor P and a damping
#    factor D (CV 12 % each, correlated 0.5; assumed), each gain a further 3 % of its own;
#  - proprioceptive weight CV 10 %, delay CV 8 %, muscle lag CV 15 % (assumed);
#  - a draw slower than -0.2 1/s is redrawn.
population:
  description: adults of 1.75 m median stature, the body mass weighed
  quantities:
    H: {median: 1.75, cv: 0.05, unit: m, description: stature}
    P: {median: 1.0, cv: 0.12, description: stiffness factor (of Kp / (m g h))}
    D: {median: 1.0, cv: 0.12, description: damping factor (of Kd / (m g h))}
  correlation: {P: {D: 0.5}}
  parameters:
    h:   {value: 0.5143*H, cv: 0.03}
    J:   {value: m*(0.55486*H)^2, cv: 0.05}
    Kp:  {scale: P*m*g*h, cv: 0.03}
    Kd:  {scale: D*m*g*h, cv: 0.03}
    W:   {scale: 1, cv: 0.10}
    tau: {scale: 1, cv: 0.08}
    T_w: {scale: 1, cv: 0.15}
  stability_margin: 0.2
