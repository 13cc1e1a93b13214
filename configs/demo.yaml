# Demo of the runner: random search on a quadratic (experiments/studies/demo.py).
#   python -m experiments configs/demo.yaml [key=value ...] [--workers N]
experiment: demo
dim: 5
cond: 10.0
iters: 100
samples: 8
sigmas: [0.05, 0.3]
seeds: [0, 1, 2]
