# Minutes-long variant of configs/bbob.yaml: all 24 functions, instances 1-2, 200 d evaluations.
#   python -m experiments configs/bbob_reduced.yaml
# ProjectionPS-CSA and CAS-MORE set the entropy by cumulative step-size adaptation.
experiment: bbob
algos: [ProjectionPS, MORE, REPS, CMA-ES, ProjectionPS-CSA, CAS-MORE]
dims: [2, 5, 10, 20]
instances: [1, 2]
budget: 200
cocopp: false
