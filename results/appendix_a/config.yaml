{experiment: appendix_a, n: 10, beta_frac: 0.9, runs: 50, seed: 0, f_dist: normal,
  f_scale: 1.0, logit_scale: 1.0, optimizer: adam, lr: 0.01, iterations: 10000, curve_every: 20,
  example: 0, batch: 10}
