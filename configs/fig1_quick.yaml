# The README's main job: Fig. 1 (experiments/studies/fig1.py) without the hyper-parameter sweep:
# all three algorithms, the 11 functions, K = 27, 9, 6, 3, 100 iterations, eps = 0.1, one
# setting each (the best of the full sweep in configs/fig1.yaml). A few minutes on 2 cores.
#   python -m experiments configs/fig1_quick.yaml --workers 2
experiment: fig1
algos: [ProjectionPS, REPS, MORE]
sample_counts: [27, 9, 6, 3]
iterations: 100
eps: 0.1
projection_betas: [0.09]
projection_lrs: [0.01]
projection_steps: 100
more_betas: [0.09]
more_ridges: [0.1]
reps_unbiased: [true]
