# Seconds-long variant of configs/appendix_a.yaml (used by
# tests/experiments/studies/test_appendix_a.py).
experiment: appendix_a
runs: 4
batch: 2
iterations: 300
curve_every: 50
