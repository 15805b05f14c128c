"""What the registered slots of one database share (the spline basis, factorised once, and the
constraint map) and each registered slot's state (its spline, free variables and pose)."""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..geometry import boundary_loops
from .spline import NEIGHBOURS, LocalSpline, Reparametrisation, SplineBasis, ThinPlateSpline, mm_per_texture_unit

#: after each L-BFGS run the vertices that slid farther than this (mm) from their expansion centre are
#: re-expanded (exact there); the others carry the expansion's third-order error (median 3e-6 mm, max
#: 3e-4 mm at 0.1 mm of sliding on the Surrey-model mean)
TRUST_MM = 0.1
#: E_R's reference for the paper's criterion: "input" penalises the change of the bi-Laplacian from the
#: input shape's (zero for an untouched shape); "none" is the original's E_R^0, which with w_R = 20
#: slid every shape, correct or not (docs/correspondence.md)
REFERENCE = "input"


class RegisteredShape:
    """State of one registered slot: its spline, the free variables z [n, 2] (mm), the rigid pose
    (v = R Phi(p + delta(z)) + t) and the local evaluator. At z = 0, R = I, t = 0 it reproduces the
    input shape (to the spline's interpolation accuracy, ~1e-9 mm)."""

    def __init__(self, spline: ThinPlateSpline, tree: cKDTree, neighbours: int,
                 reference_laplacian: Optional[torch.Tensor] = None):
        self.spline = spline
        self.reference_laplacian = reference_laplacian  # [n, 3] U^2 of the input, or None (E_R^0)
        self.local = LocalSpline(spline, tree, neighbours)
        n = spline.control.shape[0]
        self.z = torch.zeros(n, 2, dtype=torch.float64)
        self.R = torch.eye(3, dtype=torch.float64)
        self.t = torch.zeros(3, dtype=torch.float64)

    def vertices(self, param: "Reparametrisation") -> torch.Tensor:
        """[n, 3] current geometry."""
        return self.local(self.spline.control + param(self.z)) @ self.R.T + self.t


class CorrespondenceProblem:
    """Everything shared by the registered slots of one database: the spline basis (factorised
    once) and the constraint map."""

    def __init__(self, texcoords: torch.Tensor, faces: torch.Tensor, reference: torch.Tensor,
                 outer: Optional[torch.Tensor], inner: Optional[torch.Tensor], what: str = "texcoords"):
        n = texcoords.shape[0]
        if outer is None or inner is None:
            loops = boundary_loops(faces, n)
            if outer is None:
                outer = torch.from_numpy(loops[0]) if loops else torch.zeros(0, dtype=torch.long)
            if inner is None:
                inner = torch.from_numpy(np.concatenate(loops[1:])) if len(loops) > 1 else torch.zeros(0, dtype=torch.long)
        self.basis = SplineBasis(texcoords, what)
        self.mm_per_unit = mm_per_texture_unit(reference, texcoords.to(torch.float64), faces)
        self.param = Reparametrisation(self.basis.control, outer, inner, self.mm_per_unit)
        self.outer, self.inner = outer, inner
        self.trust = TRUST_MM / self.mm_per_unit

    def shape(self, vertices: torch.Tensor, operator: Optional[torch.Tensor] = None) -> RegisteredShape:
        """The state of a registered shape [n, 3]; ``operator`` (sparse bi-Laplacian) is needed for
        E_R relative to the input (:data:`REFERENCE`)."""
        ref = None
        if REFERENCE == "input":
            if operator is None:
                raise ValueError("E_R relative to the input needs the bi-Laplacian operator")
            ref = operator @ vertices.to(torch.float64)
        return RegisteredShape(self.basis.fit(vertices), self.basis.tree, NEIGHBOURS, ref)
