# rl-zoo3 hyper-parameters for TRPO-Inq: sb3-contrib's TRPO with the entropy-projected policy
# and the linear per-iteration schedule of the bound (Sec. 7); see configs/zoo/ppo_inq.yml.
#   python -m rl_zoo3.train --algo trpo --env Hopper-v5 -conf configs/zoo/trpo_inq.yml \
#       --gym-packages rl.envs -f logs
# Base hyper-parameters: rl-zoo3 2.9's hyperparams/trpo.yml (CartPole-v1; Pendulum-v1 without
# use_sde, since end_std_ratio needs the state-independent std; MuJoCo: "Ant-v4:
# &mujoco-defaults", HalfCheetah with target_kl 0.04, as in configs/appendix_b.yaml); BitFlip-v0:
# sb3-contrib's TRPO defaults.
# Discrete actions: TRPO needs bounds strictly below log n (at log n the projected policy is
# uniform for every parameter and the step size divides by zero); the default start 0.99 log n is.

CartPole-v1:
  n_envs: 2
  n_timesteps: !!float 1e5
  policy: 'rl.policies.ProjectedActorCriticPolicy'
  n_steps: 512
  batch_size: 512
  cg_damping: !!float 1e-3
  gae_lambda: 0.98
  gamma: 0.99
  learning_rate: !!float 1e-3
  n_critic_updates: 20
  callback:
    - experiments.tools.zoo.ZooEntropySchedule:
        start: null        # 0.99 log 2
        end: 0.2

Pendulum-v1:
  n_envs: 2
  n_timesteps: !!float 1e5
  policy: 'rl.policies.ProjectedActorCriticPolicy'
  n_steps: 1024
  gamma: 0.9
  n_critic_updates: 15
  callback:
    - experiments.tools.zoo.ZooEntropySchedule:
        end_std_ratio: 0.1

BitFlip-v0:
  n_envs: 1
  n_timesteps: !!float 1e5
  policy: 'rl.policies.ProjectedActorCriticPolicy'
  n_steps: 2048
  callback:
    - experiments.tools.zoo.ZooEntropySchedule:
        start: null        # 0.99 log 4
        end: 0.0

Hopper-v5: &mujoco-inq
  normalize: true
  n_envs: 2
  n_timesteps: !!float 1e6
  policy: 'rl.policies.ProjectedActorCriticPolicy'
  n_steps: 1024
  batch_size: 128
  gamma: 0.99
  gae_lambda: 0.95
  sub_sampling_factor: 1
  cg_max_steps: 25
  cg_damping: 0.1
  n_critic_updates: 20
  learning_rate: !!float 1e-3
  callback:
    - experiments.tools.zoo.ZooEntropySchedule:
        end_std_ratio: 0.1

Walker2d-v5:
  <<: *mujoco-inq

HalfCheetah-v5:
  <<: *mujoco-inq
  target_kl: 0.04

Ant-v5:
  <<: *mujoco-inq
