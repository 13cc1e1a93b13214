# Seconds-long variant of configs/appendix_b.yaml (used by
# tests/experiments/studies/test_appendix_b.py): the five variants and PPO-Proj on Hopper-v5,
# one seed, two policy iterations of 256 steps each.
experiment: appendix_b
envs: [Hopper-v5]
algos: [TRPO, TRPO-Inq, PPO, PPO-Inq, PPO-BonusEnt, PPO-Proj]
seeds: [0]
total_timesteps: 512
trpo: {n_envs: 2, n_steps: 128, batch_size: 128, n_critic_updates: 2, cg_max_steps: 5}
ppo: {n_envs: 1, n_steps: 256, batch_size: 64, n_epochs: 2}
final_window: 2
