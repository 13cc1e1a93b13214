# Seconds-long variant of configs/bitflip_sensitivity.yaml (run by the tests).
experiment: bitflip_sensitivity
bits: [2, 3]
cycles: 1
algos: [PPO, PPO-Inq]
seeds: [0, 1]
projections: [tempered]
total_timesteps: 128
n_envs: 2
trpo: {n_steps: 32, batch_size: 32, n_critic_updates: 2, cg_max_steps: 5}
ppo: {n_steps: 32, batch_size: 32, n_epochs: 1}
final_window: 2
bootstrap_reps: 100
