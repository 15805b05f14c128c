# @package _global_
# Paper section 4.2: registered shapes whose vertices slid over their surface (simulated drift),
# re-parametrised through thin-plate splines in texture space (rmm_torch.correspondence), by
# default towards what the other shapes predict (rmm_torch.stages.correspondence).
data:
  missing_rate: 0.0
  corrupt_rate: 0.0
  permuted_rate: 0.0
  drifted_rate: 0.3
trainer:
  vertex_correspondence: true
  outer_iterations: 2
