experiment: fig2
algos: [PPO, PPO-Inq, PPO-Proj]
seeds: [0, 1, 2, 3, 4]
n_bits: 4
max_steps: 40
total_timesteps: 204800
n_envs: 8
trpo: {n_steps: 256}
ppo: {n_steps: 256}
bonus_ent_coef: 0.01
entropy_start: null
entropy_end: 0.0
entropy_end_iteration: null
projections: [tempered]
final_window: 5
bootstrap_reps: 2000
