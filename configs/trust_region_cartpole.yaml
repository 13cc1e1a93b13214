# PPO and PPO-Proj on CartPole-v1 at a small budget, with SB3's PPO defaults and with ten
# times their learning rate, 3 seeds per cell, 50k steps per run, no normalisation
# (experiments/studies/trust_region_sensitivity.py). 12 runs of 1-2 min each on one core.
#   python -m experiments configs/trust_region_cartpole.yaml --workers 2
experiment: trust_region_sensitivity
envs: [CartPole-v1]
algos: [PPO, PPO-Proj]
seeds: [0, 1, 2]
cells: [[1, 10], [10, 10]]
total_timesteps: 50000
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
normalize: false
final_window: 5
save_model: false
