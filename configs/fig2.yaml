# Fig. 2 of the paper: TRPO, TRPO-Inq, PPO, PPO-Inq and PPO-BonusEnt on BitFlip (Sec. 7),
# 11 seeds (experiments/fig2.py).
#   python -m experiments configs/fig2.yaml --workers 2
# BitFlip with 4 bits and 40-step episodes: optimal return 115 (five right-to-left cycles, exact
# DP in rl/envs/bitflip.py). 55 runs of 40960 steps (20 policy iterations of 2048 steps): 22 min
# with 2 workers on the shared 2-core machine (while 4 other experiment workers ran). The curves
# still rise at the end (a 40-iteration pilot, seed 0, reached ~80 for PPO and TRPO).
# Hyper-parameters: SB3 / sb3-contrib defaults, except 8 environments x 256 steps per iteration
# (same 2048-step batch as the default 1 x 2048, batched rollouts).
experiment: fig2
algos: [TRPO, TRPO-Inq, PPO, PPO-Inq, PPO-BonusEnt]
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
n_bits: 4
max_steps: 40
total_timesteps: 40960
n_envs: 8
trpo: {n_steps: 256}
ppo: {n_steps: 256}
bonus_ent_coef: 0.01
entropy_start: null   # 0.99 log 4 = 1.372
entropy_end: null     # 0: the constraint is released at the last iteration
final_window: 5
