# rmm_torch defaults: self-validated additive + interaction completion (see rmm_torch.completion).
defaults:
  - rmm_config
  - _self_
