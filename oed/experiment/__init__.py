"""Experiments on a closed loop: discretization, experiment maps, information, noise, signals, the nonlinear predictor and the virtual subject."""
