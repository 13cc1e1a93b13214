# Seconds-long variant of configs/demo.yaml (used by tests/experiments/runner/test_runner.py).
experiment: demo
dim: 3
iters: 20
samples: 4
sigmas: [0.1, 0.5]
seeds: [0, 1]
