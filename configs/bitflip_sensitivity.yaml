# Where exploration matters: Fig. 2's five variants on BitFlip with 4, 6 and 8 bits, episodes of
# five right-to-left cycles (40, 60, 80 steps), 3 seeds per cell, 100 iterations of 2048 steps;
# the -Inq variants with the tempered soft-max (experiments/studies/bitflip_sensitivity.py).
#   python -m experiments configs/bitflip_sensitivity.yaml --workers 2
# 45 runs of 3-5 min each on one CPU core.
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
