"""Recombine what was fitted: one face's identity with another's expressions."""
from __future__ import annotations

import torch

from ..model import MultilinearModel
from .common import Fit


def transfer_expression(model: MultilinearModel, identity: Fit, expression: Fit) -> torch.Tensor:
    """[B, n, 3]: the identities of ``identity`` performing the expressions of ``expression``
    (Vlasic et al. 2005): model(identity.w_id, expression.w_exp). B is broadcast (1 with B)."""
    B = max(identity.w_id.shape[0], expression.w_exp.shape[0])
    if identity.w_id.shape[0] not in (1, B) or expression.w_exp.shape[0] not in (1, B):
        raise ValueError(f"transfer_expression: {identity.w_id.shape[0]} identities and "
                         f"{expression.w_exp.shape[0]} expressions do not broadcast")
    return model(identity.w_id.expand(B, -1), expression.w_exp.expand(B, -1))


def retarget(model: MultilinearModel, w_id: torch.Tensor, w_exp: torch.Tensor) -> torch.Tensor:
    """[T, n, 3]: one identity w_id [m2] performing an expression sequence w_exp [T, m3] (e.g. the
    ``w_exp`` of :func:`fit_scan` on each frame of another person's performance)."""
    w_id = torch.as_tensor(w_id)
    if w_id.ndim == 2 and w_id.shape[0] == 1:
        w_id = w_id[0]
    if w_id.ndim != 1:
        raise ValueError(f"retarget: w_id must be one identity [m2], got {tuple(w_id.shape)}")
    w_exp = torch.as_tensor(w_exp)
    if w_exp.ndim == 1:
        w_exp = w_exp[None]
    return model(w_id.expand(w_exp.shape[0], -1), w_exp)
