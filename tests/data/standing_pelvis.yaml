# yaml-language-server: $schema=../../schemas/model.schema.json
# A test model: standing on fixed feet as two segments (legs about the ankles, the head-arms-
# trunk segment about the hips), pushed horizontally at the pelvis (the hip joint) by the
# designed force F.  Two delayed feedback loops: the ankle torque is PD feedback of the leg
# angle, the hip torque PD feedback of the trunk angle, each through its own sensory delay
# and a muscle lag (one activation time constant for both).  Passive stiffness and damping
# at both joints.
# Orders of magnitude (Winter-style tables for a 70 kg adult): legs 26 kg with their centre
# of mass 0.5 m above the ankle, head-arms-trunk 44 kg with theirs 0.35 m above the hip,
# the hip 0.9 m above the ankle; gravity stiffness about 516 Nm/rad at the ankle and
# 151 Nm/rad at the hip; active stiffness above them; delays 0.05-0.08 s (at the nominal
# the slowest closed-loop poles are -0.64 +- 1.22j 1/s; longer delays or stronger damping
# gains make the coupled loops unstable).  The horizontal force
# at the hip enters the leg coordinate through its lever arm 0.9 cos(a1) m.
name: standing_pelvis
description: two-segment standing body (legs, trunk) pushed at the pelvis, two delayed loops
input: {name: F, unit: N, description: horizontal push at the pelvis (hip joint)}
coordinates:
  a1: {unit: rad, description: leg angle from vertical (about the ankles)}
  a2: {unit: rad, description: trunk angle from vertical (about the hips)}
parameters:
  g:    {value: 9.81, unit: m/s^2}
  m1:   {value: 26.0, unit: kg, description: mass of both legs}
  m2:   {value: 44.0, unit: kg, description: "head, arms and trunk"}
  L1:   {value: 0.90, unit: m, description: ankle to hip}
  l1:   {value: 0.50, unit: m, description: ankle to the legs' centre of mass}
  l2:   {value: 0.35, unit: m, description: hip to the trunk's centre of mass}
  J1:   {value: 2.5,  unit: kg m^2, description: legs about their centre of mass}
  J2:   {value: 3.5,  unit: kg m^2, description: trunk about its centre of mass}
  k_a:  {value: 80.0, unit: Nm/rad, description: passive ankle stiffness}
  c_a:  {value: 10.0, unit: Nms/rad, description: passive ankle damping}
  k_h:  {value: 40.0, unit: Nm/rad, description: passive hip stiffness}
  c_h:  {value: 5.0,  unit: Nms/rad, description: passive hip damping}
  Ka:   {nominal: -650.0, lower: -3000.0, upper: -100.0, unit: Nm/rad, description: ankle stiffness gain}
  Kad:  {nominal: -200.0, lower: -1000.0, upper: -10.0,  unit: Nms/rad, description: ankle damping gain}
  Kh:   {nominal: -200.0, lower: -1500.0, upper: -20.0,  unit: Nm/rad, description: hip stiffness gain}
  Khd:  {nominal: -15.0,  lower: -400.0,  upper: -2.0,   unit: Nms/rad, description: hip damping gain}
  tau_a: {nominal: 0.08,  lower: 0.03,    upper: 0.30,   unit: s, description: ankle loop delay}
  tau_h: {nominal: 0.05,  lower: 0.02,    upper: 0.25,   unit: s, description: hip loop delay}
  T_w:  {nominal: 0.04,   lower: 0.01,    upper: 0.30,   unit: s, description: muscle activation time constant}
mechanics:
  kinetic: >-
    0.5*(J1 + m1*l1^2)*da1^2 + 0.5*J2*da2^2
    + 0.5*m2*(L1^2*da1^2 + l2^2*da2^2 + 2*L1*l2*cos(a1 - a2)*da1*da2)
  potential: g*((m1*l1 + m2*L1)*cos(a1) + m2*l2*cos(a2))
  definitions:
    ankle: u_a - k_a*a1 - c_a*da1
    hip: u_p - k_h*(a2 - a1) - c_h*(da2 - da1)
  forces:
    a1: ankle - hip + F*L1*cos(a1)
    a2: hip
loop:
  - {name: ankle_pd, type: gain, gains: {a1: Ka, da1: Kad}, output: v_a}
  - {name: ankle_delay, type: delay, input: v_a, time: tau_a, pade_order: 4, output: v_a_delayed}
  - {name: ankle_muscle, type: lag, input: v_a_delayed, time_constant: T_w, output: u_a}
  - {name: hip_pd, type: gain, gains: {a2: Kh, da2: Khd}, output: v_h}
  - {name: hip_delay, type: delay, input: v_h, time: tau_h, pade_order: 4, output: v_h_delayed}
  - {name: hip_muscle, type: lag, input: v_h_delayed, time_constant: T_w, output: u_p}
outputs:
  a1:  {expression: a1, unit: rad, measured: true, noise: 0.002}
  a2:  {expression: a2, unit: rad, measured: true, noise: 0.002}
  hip: {expression: a2 - a1, unit: rad, description: hip flexion angle}
  u_a: {expression: u_a, unit: Nm, description: active ankle torque}
  u_p: {expression: u_p, unit: Nm, description: active hip torque}
