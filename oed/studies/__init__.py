"""The computations behind tables and comparisons: the variance table, the population comparison, the sequential Monte-Carlo."""
