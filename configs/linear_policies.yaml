# Linear policies on MuJoCo (experiments/studies/linear_policies.py): ProjectionPS, MORE and
# CMA-ES, Swimmer-v5 and Hopper-v5, 3 seeds, 100 iterations of K = 4 + 3 ln d episodes.
#   python -m experiments configs/linear_policies.yaml
experiment: linear_policies
envs: [Swimmer-v5, Hopper-v5]
algos: [ProjectionPS, MORE, CMA-ES]
seeds: [0, 1, 2]
iterations: 100
horizon: 1000
eps: 0.1
beta: 0.05
sigma0: 0.2
eval_every: 10
eval_episodes: 2
