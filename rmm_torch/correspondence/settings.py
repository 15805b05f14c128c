"""Settings of the vertex-correspondence step (both criteria)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List


@dataclass
class CorrespondenceSettings:
    """Vertex-correspondence step.

    criterion: ``prediction`` (default, :mod:`rmm_torch.stages.correspondence`): each registered
    shape slides over its own surface towards what the other shapes predict for it, and only when
    it disagrees with that prediction by more than ``threshold`` times the prediction's own
    tangential error (estimated over the database); ``paper`` (rmm-spec 6.2 / 6.3): E_C + w_R E_R
    inside the shape-wise pass. Why the default: on full-rank data E_C's minimum is not at the true
    correspondence (it slides shapes towards lower variance; README, "Vertex correspondence").

    Settings of ``prediction``: iterations (outer iterations: predictions again from the corrected
    shapes), modes (the re-parametrisation is z = sum of the ``modes`` smoothest vertex fields of the
    template that vanish on its boundaries, :func:`interior_basis`: the smoothness prior, and a small L-BFGS problem),
    registration_runs x registration_evals (L-BFGS runs per visit, each followed by re-expansion),
    threshold, max_move (a registration that would leave the shape's vertices farther from the input
    on average than ``max_move`` x its tangential disagreement at the start is undone: sliding onto
    the prediction moves them by about that gap; a longer slide crosses features to meet a poor
    prediction, or follows its identity's other shapes, which slid: measured, an outlier identity's
    shapes slid 7-17 mm together over three iterations without it), min_gap_edges (a shape moves
    only if its tangential disagreement also exceeds this share of the template's median edge
    length: on exactly low-rank data the predictions' error is ~1e-3 mm, and twice that is no
    correspondence error), boundary_share (a vertex slides at most this share of its texture-space
    distance to the nearest mesh-boundary vertex: beyond a boundary the spline only extrapolates),
    spline_stretch_limit (vertices where the spline's Jacobian exceeds this multiple of the mesh's
    stretch do not slide, :func:`unfaithful_vertices`), suspect (a shape that moves slides towards
    a prediction made without the shapes whose disagreement exceeds ``suspect`` x the predictions'
    error and that have not moved yet: their drift would pull the prediction; 0 turns it off;
    measured on Surrey 20 x 7, 30% drifted by 2 mm: -44% instead of -17%), error_scope
    (``expression``, default: the prediction's error is estimated per expression, over that
    expression's unmoved registered shapes, where it has at least ``min_column`` of them, else over
    the database; ``database``: one error for all). Why per expression: how well the others predict
    a shape depends on its expression (an extreme or idiosyncratic expression is predicted worse
    for every identity); measured at iteration 0 on the harder Surrey variant, 40 x 10 with 30%
    drifted, one database-wide error flags 27 drifted and 19 undrifted shapes, per-expression errors
    29 and 2. Why ``min_column`` = 30: from fewer shapes, a third of them drifted, the robust
    median is itself too uncertain; at 20 x 7 (20 per expression) per-expression errors moved fewer
    drifted shapes (plain, 2 mm: -19% against -44% with the database's; harder: +5% against 0%)
    (README, "Vertex correspondence"). blend (off by default): a shape that moves slides only the
    share 1 - P^2 / d^2 of the way to its prediction (:func:`rmm_torch.stages.correspondence.blend_share`,
    d its tangential disagreement, P its expression's prediction error), the least-error
    combination of its input and the prediction if their errors are independent. Measured (Surrey,
    seed 1; README): better at 12 x 7 with half the shapes drifted (plain, 4 mm: -27% against -16%),
    mixed at 20 x 7 (plain, 2 mm: -50% against -44% but the undrifted shapes move 0.103 mm instead
    of 0.047; 4 mm: -64% against -69%), the same on the harder variant at 40 x 10 (-32%), so it
    is not the default.

    Settings of ``paper`` (rmm-spec 6.2 / 6.3):
    w_reg: w_R of E_R^0 (original code 20, paper 0.5). sub_runs x sub_run_evals: L-BFGS sub-runs
    per shape visit, with a rigid re-alignment to the mean of the other shapes after each (original
    5 x 10). neighbours: K of :class:`LocalSpline`. domain, outer_slack, max_offset: the box and
    length constraints. history: L-BFGS memory (original 5). trust_mm: after each sub-run the
    vertices that slid farther than this (mm) from their expansion centre are re-expanded (exact
    there); the others carry the expansion's third-order error (see :class:`LocalSpline`).
    reference: ``input`` (default) makes E_R penalise the change of the bi-Laplacian from the input
    shape's, |U^2(v) - R U^2(y)|^2 / n (mu = 1 with the input as reference, R the shape's rotation);
    ``none`` is the original's E_R^0 = |U^2(v)|^2 / n. Why the default: E_R^0 is not zero at the
    input, and with w_R = 20 it outweighs E_C (builtin face: 25 against 19), so minimising it slides
    every shape, correct or not, towards a sampling that flattens the bi-Laplacian (measured: the
    undrifted shapes moved 1.4 mm and the drifted ones got worse, 0.80 -> 1.77 mm). Relative to the
    input, E_R is zero for an untouched shape and E_C alone decides whether sliding pays.
    """

    w_reg: float = 20.0
    sub_runs: int = 5
    sub_run_evals: int = 10
    neighbours: int = 16
    domain: List[float] = field(default_factory=lambda: [-0.2, 1.2])
    outer_slack: float = 0.1
    max_offset: float = 1.0
    history: int = 5
    trust_mm: float = 0.1
    reference: str = "input"
    criterion: str = "prediction"
    iterations: int = 3
    modes: int = 100
    registration_runs: int = 2
    registration_evals: int = 30
    threshold: float = 2.0
    max_move: float = 1.5
    min_gap_edges: float = 0.05
    boundary_share: float = 0.5
    spline_stretch_limit: float = 1.5
    suspect: float = 1.5
    error_scope: str = "expression"
    min_column: int = 30
    blend: bool = False

    def validate(self) -> None:
        if self.criterion not in ("prediction", "paper"):
            raise ValueError(f"correspondence criterion must be 'prediction' or 'paper', got '{self.criterion}'")
        if self.iterations < 1 or self.modes < 1 or self.registration_runs < 1 or self.registration_evals < 1:
            raise ValueError("correspondence iterations, modes, registration_runs and registration_evals must be >= 1")
        if self.suspect < 0.0:
            raise ValueError(f"correspondence suspect must be >= 0, got {self.suspect}")
        if self.error_scope not in ("expression", "database"):
            raise ValueError(f"correspondence error_scope must be 'expression' or 'database', got '{self.error_scope}'")
        if self.min_column < 2:
            raise ValueError(f"correspondence min_column must be >= 2, got {self.min_column}")
        if not self.spline_stretch_limit > 1.0:
            raise ValueError(f"correspondence spline_stretch_limit must be > 1, got {self.spline_stretch_limit}")
        if not 0.0 < self.boundary_share < 1.0:
            raise ValueError(f"correspondence boundary_share must lie in (0, 1), got {self.boundary_share}")
        if self.min_gap_edges < 0.0:
            raise ValueError(f"correspondence min_gap_edges must be >= 0, got {self.min_gap_edges}")
        if not self.max_move > 0.0:
            raise ValueError(f"correspondence max_move must be > 0, got {self.max_move}")
        if not self.threshold > 1.0:
            raise ValueError(f"correspondence threshold must be > 1 (a shape moves only when it disagrees with its "
                             f"prediction by more than threshold x the prediction's error), got {self.threshold}")
        if self.sub_runs < 1 or self.sub_run_evals < 1 or self.neighbours < 3:
            raise ValueError("correspondence sub_runs and sub_run_evals must be >= 1, neighbours >= 3")
        if self.history < 1:
            raise ValueError(f"correspondence history must be >= 1, got {self.history}")
        if self.w_reg < 0 or self.trust_mm <= 0:
            raise ValueError("correspondence w_reg must be >= 0 and trust_mm > 0")
        if self.reference not in ("input", "none"):
            raise ValueError(f"correspondence reference must be 'input' or 'none', got '{self.reference}'")
        if len(self.domain) != 2 or not self.domain[0] < 0.0 < 1.0 < self.domain[1]:
            raise ValueError(f"correspondence domain must contain [0, 1], got {self.domain}")
