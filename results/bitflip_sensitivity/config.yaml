experiment: bitflip_sensitivity
bits: [4, 6, 8]
cycles: 5
algos: [TRPO, TRPO-Inq, PPO, PPO-Inq, PPO-BonusEnt]
seeds: [0, 1, 2]
projections: [tempered]
total_timesteps: 204800
n_envs: 8
trpo: {n_steps: 256}
ppo: {n_steps: 256}
bonus_ent_coef: 0.01
final_window: 5
bootstrap_reps: 2000
