# Seconds-long variant of configs/linear_policies.yaml (used by
# tests/experiments/studies/test_linear_policies.py).
experiment: linear_policies
envs: [Swimmer-v5]
seeds: [0]
iterations: 2
horizon: 20
eval_every: 1
eval_episodes: 1
