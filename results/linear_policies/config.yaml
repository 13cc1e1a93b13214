experiment: linear_policies
envs: [Swimmer-v5, Hopper-v5]
algos: [ProjectionPS, ProjectionPS-CSA, MORE, CAS-MORE, CMA-ES]
seeds: [0, 1, 2, 3, 4]
env_seeds:
  Hopper-v5: [0, 1, 2]
iterations: 100
horizon: 1000
eps: 0.1
cas_more_eps: 0.5
beta: 0.05
more_ridge: 0.1
sigma0: 0.2
eval_every: 10
eval_episodes: 2
