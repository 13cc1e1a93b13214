# Appendix B at the standard MuJoCo budget: Hopper-v5 and HalfCheetah-v5, the five variants and
# PPO-Proj, 3 seeds, 1M steps each (experiments/studies/appendix_b.py). 36 runs of 11-26 min each
# on one CPU core (about 11 worker-hours): run it in the background, and commit the records in
# results/appendix_b_standard/runs/ as they finish, so another machine resumes.
#   python -m experiments configs/appendix_b_standard.yaml --workers 2
#   python -m experiments configs/appendix_b_standard.yaml --report-only
# The paper's full setting (4 tasks x 11 seeds) is configs/appendix_b.yaml, for a Ray cluster:
#   python -m experiments configs/appendix_b.yaml --ray-address ADDR
# Hyper-parameters as configs/appendix_b.yaml (rl-zoo3 2.9's MuJoCo defaults, the same for every
# variant and task).
experiment: appendix_b
envs: [Hopper-v5, HalfCheetah-v5]
algos: [TRPO, TRPO-Inq, PPO, PPO-Inq, PPO-BonusEnt, PPO-Proj]
seeds: [0, 1, 2]
total_timesteps: 1000000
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
entropy_end_std_ratio: 0.5
final_window: 10
save_model: true
