# Where a hard trust region should pay: PPO and PPO-Proj on Hopper-v5 with larger steps, 3 seeds
# per cell, 200k steps per run (experiments/studies/trust_region_sensitivity.py). Cells:
# learning rate x1, x3, x10 with 10 epochs per rollout, and x1 with 30 epochs; the rest is the
# Appendix B setting (rl-zoo3's MuJoCo PPO, VecNormalize, PPO-Proj's defaults). 24 runs of 6-17
# min each on one CPU core (a 30-epoch run about twice a 10-epoch one; about 4 worker-hours on
# a shared machine): run it in the background and commit the records in
# results/trust_region_sensitivity/runs/ as they finish.
#   python -m experiments configs/trust_region_sensitivity.yaml --workers 2
#   python -m experiments configs/trust_region_sensitivity.yaml --report-only
experiment: trust_region_sensitivity
envs: [Hopper-v5]
algos: [PPO, PPO-Proj]
seeds: [0, 1, 2]
cells: [[1, 10], [3, 10], [10, 10], [1, 30]]
total_timesteps: 200000
ppo:
  n_envs: 1
  n_steps: 2048
  batch_size: 64
  n_epochs: 10
  learning_rate: 3.0e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
ppo_proj: {}
normalize: true
entropy_end_std_ratio: 0.5
final_window: 10
save_model: false
