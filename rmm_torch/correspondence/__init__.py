"""Vertex correspondence: registered shapes whose vertices slid over their surface, re-parametrised
through thin-plate splines in texture space (paper section 4.2, rmm-spec section 6).

- :mod:`.spline`: the thin-plate spline, its once-per-database factorisation, the O(n K) local
  evaluator and the box constraints;
- :mod:`.settings`: :class:`CorrespondenceSettings`;
- :mod:`.problem`: what one database's registered slots share, and each one's state;
- :mod:`.paper`: the paper's criterion, E_C + w_R E_R over a shape's parameters (run inside the
  shape-wise pass);
- :mod:`.prediction`: registration of a shape to what the other shapes predict for it;
- :mod:`.stage`: the stage that registers drifted shapes to their predictions (the default criterion).

The drift simulator is :func:`rmm_torch.synthetic.simulate_drift`.
"""
from .paper import optimise_correspondence
from .problem import CorrespondenceProblem, RegisteredShape
from .prediction import (blend_share, expression_errors, interior_basis, keep_on_the_surface,
                         prediction_error, register_to_prediction, tangential_disagreement, unfaithful_vertices)
from .settings import CorrespondenceSettings
from .spline import LocalSpline, Reparametrisation, SplineBasis, ThinPlateSpline, mm_per_texture_unit

__all__ = ["CorrespondenceProblem", "RegisteredShape", "optimise_correspondence", "blend_share", "expression_errors",
           "interior_basis", "keep_on_the_surface", "prediction_error", "register_to_prediction",
           "tangential_disagreement", "unfaithful_vertices", "CorrespondenceSettings", "LocalSpline",
           "Reparametrisation", "SplineBasis", "ThinPlateSpline", "mm_per_texture_unit"]
