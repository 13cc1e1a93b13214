experiment: trust_region_sensitivity
envs: [Hopper-v5]
algos: [PPO, PPO-Proj]
seeds: [0, 1, 2]
cells:
- [1.0, 10]
- [3.0, 10]
- [10.0, 10]
- [1.0, 30]
total_timesteps: 200000
ppo: {n_envs: 1, n_steps: 2048, batch_size: 64, n_epochs: 10, learning_rate: 0.0003,
  gamma: 0.99, gae_lambda: 0.95, clip_range: 0.2, ent_coef: 0.0}
ppo_proj: {}
normalize: true
entropy_end_std_ratio: 0.5
final_window: 10
save_model: false
bootstrap_reps: 2000
