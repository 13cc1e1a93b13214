# Minutes-long variant of configs/linear_policies.yaml: Swimmer-v5 only, 3 seeds, 25 iterations
# of K = 12 episodes (300 training episodes per run).
#   python -m experiments configs/linear_policies_reduced.yaml
experiment: linear_policies
envs: [Swimmer-v5]
seeds: [0, 1, 2]
iterations: 25
eval_every: 5
eval_episodes: 1
