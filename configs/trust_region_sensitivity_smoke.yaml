# A few seconds of configs/trust_region_sensitivity.yaml, for the tests: every code path, no
# result to read.
#   python -m experiments configs/trust_region_sensitivity_smoke.yaml
experiment: trust_region_sensitivity
envs: [Pendulum-v1]
algos: [PPO, PPO-Proj]
seeds: [0]
cells: [[1, 2], [10, 2]]
total_timesteps: 768
ppo: {n_steps: 256, batch_size: 64, n_epochs: 2, learning_rate: 3.0e-4}
final_window: 2
