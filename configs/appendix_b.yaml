# Appendix B of the paper (Fig. 4): TRPO, TRPO-Inq, PPO, PPO-Inq and PPO-BonusEnt on four
# gymnasium MuJoCo v5 tasks, 11 seeds, 1M steps each (experiments/studies/appendix_b.py).
#   python -m experiments configs/appendix_b.yaml --workers N      (or --ray-address ADDR)
# 220 runs; about 1M / 400 steps/s = 40 min each on one busy CPU core, so use a cluster (see
# README, "Cluster runs with Ray").
#
# Hyper-parameters: rl-zoo3 2.9's MuJoCo settings (installed rl_zoo3/hyperparams/*.yml).
#  trpo: trpo.yml "Ant-v4: &mujoco-defaults" (<<: *pybullet-defaults), shared by Hopper-v4,
#        Walker2d-v4 and HalfCheetah-v4 (HalfCheetah adds target_kl: 0.04).
#  ppo:  ppo.yml "Ant-v4: &mujoco-defaults" = normalize: true + SB3's PPO defaults (written out
#        here). The zoo's per-task tuned PPO entries are not used: each has its own ent_coef and
#        log_std_init=-2, i.e. a different entropy treatment per task and variant.
# Both use the default policy (64x64 tanh, log_std_init=0) and collect 2048 steps/iteration.
experiment: appendix_b
envs: [Hopper-v5, Walker2d-v5, HalfCheetah-v5, Ant-v5]
algos: [TRPO, TRPO-Inq, PPO, PPO-Inq, PPO-BonusEnt]
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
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
# PPO-BonusEnt: the entropy bonus coefficient (the PPO paper's Atari value; an assumption, the
# paper does not give its value).
bonus_ent_coef: 0.01
# TRPO-Inq / PPO-Inq: the bound falls linearly, once per iteration, from the initial policy's
# entropy to that of a std 0.5x the initial one in every action dimension (-0.69 nats/dim). Not
# given in the paper; chosen so that the bound binds: the baselines lower their entropy by only
# ~0.2 nats/dim in their first 49k steps (reduced run), and a bound ending at 0.1x (-2.3 nats/dim)
# never bound there. An estimate for 1M steps: check "bound active" in appendix_b.md.
entropy_end_std_ratio: 0.5
final_window: 10
save_model: true
