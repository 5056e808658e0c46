"""Identification: the output-error estimator and the simulated trials."""
