experiment: linear_policies
envs: [Swimmer-v5]
algos: [ProjectionPS, MORE, CMA-ES]
seeds: [0, 1, 2]
iterations: 25
horizon: 1000
eps: 0.1
beta: 0.05
more_ridge: 0.1
sigma0: 0.2
eval_every: 5
eval_episodes: 1
