"""Corrupt scans: what turns an unregistered scan into a completed shape in correspondence.

- :mod:`.alignment`: a prepared scan (normals, kd-tree), landmark alignment, ICP, the overlap check;
- :mod:`.subspace`: the residual subspace of the completion and the MAP fit in it;
- :mod:`.surface`: the non-rigid surface fit by a smooth displacement field;
- :mod:`.baseline`: HaLRTC+MM (paper section 5.2);
- :mod:`.stage`: the stage of :meth:`rmm_torch.RMMTrainer.fit` (its settings, the per-slot fits);
- :mod:`.choice`: which fit pays on a database, by self-validation on simulated scans.

The data term E_D is :mod:`rmm_torch.energies.data_term`; the model fit to a raw scan is
:func:`rmm_torch.fitting.fit_scan`; the scan simulator is :func:`rmm_torch.synthetic.simulate_scan`.
All transforms map model coordinates to scan coordinates; the scan itself is never moved.
"""
from .alignment import ICP_ITERATIONS, PreparedScan, icp, landmark_alignment, landmark_residuals, overlap
from .subspace import SubspaceFit, fit_subspace, residual_subspace
from .surface import SurfaceFit, fit_surface, scan_noise, smooth_basis

__all__ = ["ICP_ITERATIONS", "PreparedScan", "icp", "landmark_alignment", "landmark_residuals", "overlap",
           "SubspaceFit", "fit_subspace", "residual_subspace", "SurfaceFit", "fit_surface", "scan_noise",
           "smooth_basis"]
