# rl-zoo3 hyper-parameters for PPO-Inq: PPO with the entropy-projected policy and the linear
# per-iteration schedule of the bound (Sec. 7). Not a fork of the zoo: --algo ppo builds SB3's
# PPO, `policy` is our projected policy by class path, and the schedule is a callback.
#   python -m rl_zoo3.train --algo ppo --env CartPole-v1 -conf configs/zoo/ppo_inq.yml \
#       --gym-packages rl.envs -f logs
# (experiments/tools/zoo.py documents ZooEntropySchedule: start/end in nats, null = defaults;
#  end_std_ratio for Box actions: end at a std this times the initial one in every dimension.)
# Base hyper-parameters: rl-zoo3 2.9's hyperparams/ppo.yml (CartPole-v1 tuned; Pendulum-v1
# tuned, without its use_sde: the projected policy supports gSDE, but end_std_ratio needs the
# state-independent std; MuJoCo: "Ant-v4: &mujoco-defaults", as in configs/appendix_b.yaml),
# BitFlip-v0: SB3's PPO defaults. YAML 1.1 floats: !!float 1e-3.

CartPole-v1:
  n_envs: 8
  n_timesteps: !!float 1e5
  policy: 'rl.policies.ProjectedActorCriticPolicy'
  n_steps: 32
  batch_size: 256
  gae_lambda: 0.8
  gamma: 0.98
  n_epochs: 20
  ent_coef: 0.0
  learning_rate: lin_0.001
  clip_range: lin_0.2
  callback:
    - experiments.tools.zoo.ZooEntropySchedule:
        start: null        # 0.99 log 2
        end: 0.2

Pendulum-v1:
  n_envs: 4
  n_timesteps: !!float 1e5
  policy: 'rl.policies.ProjectedActorCriticPolicy'
  n_steps: 1024
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 1e-3
  clip_range: 0.2
  callback:
    - experiments.tools.zoo.ZooEntropySchedule:
        end_std_ratio: 0.1

BitFlip-v0:
  n_envs: 1
  n_timesteps: !!float 1e5
  policy: 'rl.policies.ProjectedActorCriticPolicy'
  n_steps: 2048
  batch_size: 64
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.0
  callback:
    - experiments.tools.zoo.ZooEntropySchedule:
        start: null        # 0.99 log 4
        end: 0.0           # the constraint is released at the last iteration

Hopper-v5: &mujoco-inq
  normalize: true
  n_envs: 1
  n_timesteps: !!float 1e6
  policy: 'rl.policies.ProjectedActorCriticPolicy'
  n_steps: 2048
  batch_size: 64
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  callback:
    - experiments.tools.zoo.ZooEntropySchedule:
        end_std_ratio: 0.1

Walker2d-v5:
  <<: *mujoco-inq

HalfCheetah-v5:
  <<: *mujoco-inq

Ant-v5:
  <<: *mujoco-inq
