# rmm-train: complete a face database and learn its multilinear model.
defaults:
  - data: synthetic
  - trainer: default
  - experiment: null
  - _self_

# run outputs go to Hydra's run dir (outputs/<date>/<time>, or multirun/... for -m sweeps)
# continue a killed run from checkpoint.pt in its run dir (set hydra.run.dir to that dir)
resume: false
# progress bars on stderr for the long steps (reading, Gram matrix, self-validation, shape-wise
# pass, writing): auto = when stderr is a terminal, or true / false
progress: auto
metrics:
  specificity_samples: 2000
  seed: 0

hydra:
  help:
    app_name: rmm-train
    template: |-
      rmm-train: complete an imperfect identity x expression face database (missing shapes,
      corrupt scans, mislabelled expressions, drifted correspondence) and learn its multilinear
      model (Bolkart & Wuhrer, CVPR 2016, and beyond). Writes model.npz, the completed shapes,
      metrics.json, figures (report/) and TensorBoard logs (tb/) into the run dir.

      Usage: rmm-train [KEY=VALUE ...]        (Hydra overrides; -m KEY=A,B sweeps one run per value)

      Data (data=...):
        synthetic          built-in faces, no files needed (default; truth known)
        sfm                databases drawn from the Surrey Face Model: data.path=.../sfm_face_3448.npz
        reference_layout   the original tool's folder: data.root=FOLDER (FileCollection.txt, ...)
        data.identities, data.expressions, data.missing_rate, data.corrupt_rate,
        data.permuted_rate, data.drifted_rate, data.seed   size and damage of a drawn database

      Experiments (experiment=...):
        missing            complete missing shapes (paper 5.1)
        corrupt            corrupt scans plus missing shapes (paper 5.2)
        relabel            mislabelled expressions (paper 5.3)
        full               missing + corrupt + mislabelled at once (the demo)
        correspondence     registered shapes whose vertices drifted (paper 4.2)

      Main options:
        trainer=paper                      the original tool: AVS + 10 shape-wise L-BFGS passes
        trainer.completion=NAME            auto (default) | interaction | additive | two_way | avs | halrtc | rmm
        trainer.relabel=true               relabel mislabelled expressions
        trainer.use_scans=false            complete corrupt slots like missing ones
        trainer.scans.fit_method=NAME      auto (default: chosen by self-validation) | subspace | model | both
        trainer.vertex_correspondence=true slide drifted registered shapes over their surface
                                           towards what the other shapes predict
                                           (trainer.correspondence.criterion=paper: the paper's E_C)
        trainer.outer_iterations=N         shape-wise passes (default 10)
        trainer.shape_wise.refine_missing=true   run the shape-wise pass after any completion
        trainer.seed=N, trainer.runtime.threads=N
        trainer.dtype=float32              float32 end to end (half the memory; large databases)
        progress=true|false                progress bars (default auto: when stderr is a terminal)
        resume=true hydra.run.dir=DIR      continue a killed run from DIR/checkpoint.pt
        --cfg job                          print every setting (trainer.*, data.*) with its value

      Examples:
        rmm-train experiment=full
        rmm-train data=reference_layout data.root=../shared/data/rmm_example
        rmm-train data=sfm data.path=../shared/data/sfm_face_3448.npz data.missing_rate=0.25
        rmm-train -m experiment=missing data.missing_rate=0.1,0.3 && rmm-report multirun/*/*/*

      Every setting with its default and one line of documentation: rmm-train --cfg job. Bad values end with
      'rmm-train: error: ...' and exit code 2.
