# Reduced budget of configs/appendix_b.yaml (same code and hyper-parameters) that finishes in
# about 45-60 min on a 2-core machine with --workers 2:
#   nohup python -m experiments configs/appendix_b_reduced.yaml --workers 2 > /tmp/appb.log 2>&1 &
# Measured with 2 workers on the shared machine (steps/s per worker): Hopper PPO 544 / TRPO 705,
# Walker2d 392 / 647, HalfCheetah 396 / 460, Ant 240 / 265. 40 runs x 49152 steps (24
# iterations of 2048) ~ 5000 worker-seconds ~ 42 min on 2 workers.
# Only the start of learning is visible at this budget (the paper uses 1M steps, 11 seeds).
# entropy_end_std_ratio 0.9 (full config: 0.5): in 49152 steps the baselines lower their
# entropy by only 0.1-0.2 nats per action dimension (measured, seed 0 of Hopper and Walker2d), so
# a bound falling to a std 0.1x the initial one (-2.3 nats/dim) in 24 iterations never binds (a
# first attempt at 0.1: the -Inq runs equalled their baselines); ending at 0.9x (-0.105 nats/dim)
# makes it bind within the budget.
experiment: appendix_b
envs: [Hopper-v5, Walker2d-v5, HalfCheetah-v5, Ant-v5]
algos: [TRPO, TRPO-Inq, PPO, PPO-Inq, PPO-BonusEnt]
seeds: [0, 1]
total_timesteps: 49152
normalize: true
trpo:
  n_envs: 2
  n_steps: 1024
  batch_size: 128
  gamma: 0.99
  gae_lambda: 0.95
  sub_sampling_factor: 1
  cg_max_steps: 25
  cg_damping: 0.1
  n_critic_updates: 20
  learning_rate: 1.0e-3
trpo_env:
  HalfCheetah-v5: {target_kl: 0.04}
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
ppo_env: {}
bonus_ent_coef: 0.01
entropy_end_std_ratio: 0.9
final_window: 5
save_model: true
