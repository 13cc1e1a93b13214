experiment: bbob
algos: [ProjectionPS, MORE, REPS, CMA-ES, ProjectionPS-CSA, CAS-MORE]
dims: [2, 5, 10, 20]
functions: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20,
  21, 22, 23, 24]
instances: [1, 2]
budget: 200
eps: 0.1
cas_more_eps: 0.5
beta: 0.05
more_ridge: 0.1
sigma0: 2.0
seed: 0
cocopp: false
