# Seconds-long variant of configs/bbob.yaml (used by tests/experiments/studies/test_bbob.py).
experiment: bbob
dims: [2]
functions: [1, 8, 15]
instances: [1]
budget: 30
cocopp: false
