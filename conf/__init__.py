"""rmm-train's Hydra configuration (``data/``, ``trainer/``, ``experiment/``), shipped with the
package as ``rmm_torch.conf`` (see setup.cfg) so an installed wheel finds it from any folder."""
