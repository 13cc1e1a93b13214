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
projection_exact: [false]
more_betas: [0.02, 0.05, 0.09, .inf]
more_ridges: [1.0e-06, 0.001, 0.1]
reps_unbiased: [false, true]
kl_runs: [0, 1]
