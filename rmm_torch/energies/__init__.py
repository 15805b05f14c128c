"""The RMM energies, one per module, as pure tensor functions and as terms for the L-BFGS closures
(:mod:`rmm_torch.optim`):

- :mod:`.compactness`: E_C, multilinear compactness (paper eq. 4), over the whole tensor and as a
  function of one shape with the others fixed;
- :mod:`.smoothness`: E_R, bi-Laplacian smoothness relative to a reference (paper eq. 6-7);
- :mod:`.data_term`: E_D, the truncated point-to-plane distance to a scan (paper eq. 5).

Conventions: a data tensor is [d2, d3, d1] with d1 = 3n coordinates ordered x1, y1, z1, x2, ...
(``shapes.reshape(d2, d3, -1)`` of a [d2, d3, n, 3] tensor).
"""
from .compactness import (DELTA, GramCache, ShapeCompactness, compactness, compactness_from_covariances, logdet_spd,
                          logdet_spd_numpy)
from .data_term import RHO, DataTerm, point_to_plane_energy
from .smoothness import Smoothness, SmoothnessTerm, bilaplacian_operator, smoothness

__all__ = ["DELTA", "GramCache", "ShapeCompactness", "compactness", "compactness_from_covariances", "logdet_spd",
           "logdet_spd_numpy", "RHO", "DataTerm", "point_to_plane_energy", "Smoothness", "SmoothnessTerm",
           "bilaplacian_operator", "smoothness"]
