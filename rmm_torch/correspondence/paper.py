"""The paper's criterion for vertex correspondence (rmm-spec 6.2 / 6.3): each registered shape's
spline parameters minimise E_C + w_R E_R with the other shapes fixed, inside the shape-wise pass.
E_R is relative to the input's bi-Laplacian by default (the original's E_R^0 is an option; see
:class:`~rmm_torch.correspondence.settings.CorrespondenceSettings` for why).
"""
from __future__ import annotations


import torch

from ..geometry import fit_similarity
from ..optim import FunctionTerm, LBFGSSettings, lbfgs_minimise
from .problem import CorrespondenceProblem, RegisteredShape


#: L-BFGS sub-runs per shape visit and evaluations per sub-run, each followed by a rigid re-alignment
#: to the mean of the other shapes (the original's 5 x 10), and the L-BFGS memory (the original's 5)
SUB_RUNS = 5
SUB_RUN_EVALS = 10
HISTORY = 5


def optimise_correspondence(state: RegisteredShape, problem: CorrespondenceProblem, compactness_term,
                            smoothness_term, excluded_mean: torch.Tensor, energy_scale: bool,
                            w_reg: float) -> dict:
    """One visit of a registered shape: :data:`SUB_RUNS` L-BFGS sub-runs of E_C + ``w_reg`` E_R over z,
    each followed by re-expansion of the local spline where the parameters moved, acceptance only
    if the energy went down, and a rigid re-alignment (rotation + translation) of the shape to
    ``excluded_mean`` [n, 3] (mean of the other shapes). Unlike the original, the re-alignment is
    also kept only if it lowers the energy: a Procrustes fit to the mean of the others is not an
    E_C step, and on the built-in database it raised E from 19.02 to 19.31 in one visit, undoing
    the sub-runs' gain.

    ``compactness_term``: object with ``value_and_grad(v [3n]) -> (float, [3n])`` (E_C with the other
    shapes fixed); ``smoothness_term``: :class:`rmm_torch.energies.Smoothness`. Updates ``state`` in
    place; returns {"energy_before", "energy_after", "accepted" (sub-runs kept), "realigned"
    (re-alignments kept), "evaluations"}. The energy never goes up.
    """
    param, control = problem.param, problem.basis.control
    n = control.shape[0]
    evaluations = [0]
    target = [None]

    def energy(z: torch.Tensor, with_grad: bool = True):
        zt = z.detach().clone().requires_grad_(with_grad)
        alpha = control + param(zt)
        phi, vjp = state.local.value_and_vjp(alpha.detach())
        v = phi @ state.R.T + state.t
        ec, gc = compactness_term.value_and_grad(v.reshape(-1))
        er, gr = smoothness_term.value_and_grad(v, target[0])
        value = ec + w_reg * er
        evaluations[0] += 1
        if not with_grad:
            return value, None
        g_phi = (gc.view(n, 3) + w_reg * gr.view(n, 3)) @ state.R
        alpha.backward(vjp(g_phi))
        return value, zt.grad

    def set_target():
        if state.reference_laplacian is not None:  # the reference turns with the shape
            target[0] = state.reference_laplacian @ state.R.T

    term, lbfgs = FunctionTerm(energy), LBFGSSettings(SUB_RUN_EVALS, HISTORY)
    set_target()
    before = energy(state.z, False)[0]
    current = before
    accepted = realigned = 0
    for _ in range(SUB_RUNS):
        scale, initial = 1.0, None
        if energy_scale:
            initial = energy(state.z)
            scale = float(initial[1].abs().max().clamp_min(1e-300))
        z = state.z.clone()
        lbfgs_minimise(term, z, lbfgs, scale, initial, best_value=current)
        best_z = z.detach()
        # the sub-run saw the local model; re-expand at its result and check with the exact geometry
        previous = state.local.state_dict()
        state.local.recentre(control + param(best_z), problem.trust)
        value = energy(best_z, False)[0]
        if value < current:
            state.z, current = best_z, value
            accepted += 1
        else:
            state.local.load_state_dict(previous)
        v = state.vertices(param)
        rigid = fit_similarity(v, excluded_mean, scale=False)
        pose = state.R, state.t
        state.R, state.t = rigid.R @ state.R, rigid.R @ state.t + rigid.t
        set_target()
        aligned = energy(state.z, False)[0]
        if aligned < current:
            current, realigned = aligned, realigned + 1
        else:  # the alignment is a move like the others: kept only if E goes down
            state.R, state.t = pose
            set_target()
    return {"energy_before": before, "energy_after": current, "accepted": accepted, "realigned": realigned,
            "evaluations": evaluations[0]}
