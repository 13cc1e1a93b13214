# Linear policies on MuJoCo (experiments/studies/linear_policies.py): the five direct searchers
# on Swimmer-v5 (5 seeds) and Hopper-v5 (3 seeds), 100 iterations of K = 4 + 3 ln d episodes
# (1200 training episodes on Swimmer, 1400 on Hopper); CAS-MORE within KL <= cas_more_eps.
#   python -m experiments configs/linear_policies.yaml --workers 2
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
sigma0: 0.2
eval_every: 10
eval_episodes: 2
