# BBOB (experiments/studies/bbob.py): the six direct searchers on the 24 noiseless functions at
# d = 2, 5, 10, 20, COCO's instances 1-3, 1000 d evaluations, K = 4 + 3 ln d for all.
# ProjectionPS-CSA and CAS-MORE set the entropy by cumulative step-size adaptation; CAS-MORE
# within KL <= cas_more_eps (its own mean bound), the others within eps.
#   python -m experiments configs/bbob.yaml --workers 2
experiment: bbob
algos: [ProjectionPS, ProjectionPS-CSA, MORE, CAS-MORE, REPS, CMA-ES]
dims: [2, 5, 10, 20]
functions: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24]
instances: [1, 2, 3]
budget: 1000
eps: 0.1
cas_more_eps: 0.5
beta: 0.05
more_ridge: 0.1
sigma0: 2.0
cocopp: true
