# Appendix A: f∘g vs projected gradient vs Lagrange multipliers
# (experiments/studies/appendix_a.py).
# 50 problems: n = 10 actions, f(i) ~ N(0, 1), initial logits ~ N(0, 1), beta = 0.9 log n;
# Adam, lr 0.01, 10000 iterations for (a) and (b); float64.
experiment: appendix_a
n: 10
beta_frac: 0.9
runs: 50
seed: 0
f_dist: normal
f_scale: 1.0
logit_scale: 1.0
optimizer: adam
lr: 0.01
iterations: 10000
curve_every: 20
example: 0
batch: 10
