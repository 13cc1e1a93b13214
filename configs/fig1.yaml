# Fig. 1 of the paper (experiments/studies/fig1.py): ProjectionPS, REPS and MORE on the 11
# random smooth 2-D functions, K = 27, 9, 6, 3 samples per iteration, eps = 0.1, 100 iterations,
# small sweep.
#   python -m experiments configs/fig1.yaml --workers 2
experiment: fig1
algos: [ProjectionPS, REPS, MORE]
sample_counts: [27, 9, 6, 3]
iterations: 100
eps: 0.1
function_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
noise_std: 0.0
seed: 0
projection_betas: [0.02, 0.05, 0.09]
projection_lrs: [0.01, 0.03]
projection_steps: 100
more_betas: [0.02, 0.05, 0.09, .inf]
more_ridges: [1.0e-6, 1.0e-3, 1.0e-1]
reps_unbiased: [false, true]
kl_runs: [0, 1]
