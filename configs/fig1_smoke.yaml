# Seconds-long variant of configs/fig1.yaml (used by tests/experiments/studies/test_fig1.py).
experiment: fig1
sample_counts: [9, 3]
iterations: 6
function_seeds: [0, 1, 2]
projection_betas: [0.05]
projection_lrs: [0.01]
projection_steps: 10
more_betas: [0.05]
more_ridges: [1.0e-3]
reps_unbiased: [false, true]
