# rmm-train: complete a face database and learn its multilinear model.
defaults:
  - data: synthetic
  - trainer: default
  - experiment: null
  - _self_

# run outputs go to Hydra's run dir (outputs/<date>/<time>, or multirun/... for -m sweeps)
# continue a killed run from checkpoint.pt in its run dir (set hydra.run.dir to that dir)
resume: false
metrics:
  specificity_samples: 2000
  seed: 0
