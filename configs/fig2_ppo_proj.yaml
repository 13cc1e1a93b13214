# PPO-Proj on BitFlip in the Fig. 2 setting (configs/fig2.yaml: 4 bits, 40 steps, 100
# iterations of 8 x 256 steps, SB3's PPO defaults), beside PPO and PPO-Inq with the tempered
# soft-max, 5 seeds each (experiments/studies/fig2.py). 15 runs of 1-3 min each on one core.
#   python -m experiments configs/fig2_ppo_proj.yaml --workers 2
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
entropy_start: null          # 0.99 log 4 = 1.372
entropy_end: 0.0
entropy_end_iteration: null  # reached at the last iteration
projections: [tempered]
final_window: 5
