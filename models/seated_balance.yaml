# Seated balance model: nominal virtual subject (../shared/spec/seated-balance-model.md).
# Physiologically plausible choices for a 75 kg, 1.75 m adult on a backdrivable
# seat (Winter-style anthropometric tables, standing-balance fits), not values
# from the paper, which defers its numbers to an unpublished supplement.
name: seated_balance
fixed:
  g:   {value: 9.81,  unit: m/s^2}
  M1:  {value: 40.0,  unit: kg}
  M2:  {value: 40.0,  unit: kg}
  k_h: {value: 100.0, unit: Nm/rad}
  c_h: {value: 10.0,  unit: Nms/rad}
  k_r: {value: 100.0, unit: Nm/rad}
  c_r: {value: 20.0,  unit: Nms/rad}
# Estimated parameters theta, in the order of the paper's Table 1.
parameters:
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
# Human feedback loop structure.
loop:
  pade_order: 5
