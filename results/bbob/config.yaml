experiment: bbob
algos: [ProjectionPS, ProjectionPS-CSA, MORE, CAS-MORE, REPS, CMA-ES]
dims: [2, 5, 10, 20]
functions: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20,
  21, 22, 23, 24]
instances: [1, 2, 3]
budget: 1000
eps: 0.1
cas_more_eps: 0.5
beta: 0.05
more_ridge: 0.1
sigma0: 2.0
seed: 0
cocopp: true
