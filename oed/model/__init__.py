"""Model files -> safe expressions -> Euler-Lagrange mechanics -> loop blocks -> one nonlinear closed loop."""
