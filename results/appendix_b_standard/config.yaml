experiment: appendix_b
envs: [Hopper-v5, HalfCheetah-v5]
algos: [TRPO, TRPO-Inq, PPO, PPO-Inq, PPO-BonusEnt, PPO-Proj]
seeds: [0, 1, 2]
total_timesteps: 1000000
trpo: {n_envs: 2, n_steps: 1024, batch_size: 128, gamma: 0.99, gae_lambda: 0.95, sub_sampling_factor: 1,
  cg_max_steps: 25, cg_damping: 0.1, n_critic_updates: 20, learning_rate: 0.001}
ppo: {n_envs: 1, n_steps: 2048, batch_size: 64, n_epochs: 10, learning_rate: 0.0003,
  gamma: 0.99, gae_lambda: 0.95, clip_range: 0.2, ent_coef: 0.0}
trpo_env:
  HalfCheetah-v5: {target_kl: 0.04}
ppo_env: {}
ppo_proj: {}
normalize: true
bonus_ent_coef: 0.01
entropy_end_std_ratio: 0.5
final_window: 10
save_model: true
