"""HaLRTC+MM (paper section 5.2), the corrupt-scan baseline: HaLRTC completion, then a multilinear
model of it fitted to each corrupt slot's scan."""
from __future__ import annotations

import torch

from ..completion.baselines import halrtc
from ..database import FaceDatabase
from ..errors import DataError
from ..energies.data_term import RHO
from ..model import MultilinearModel
from .alignment import PreparedScan, landmark_alignment
from .subspace import fit_subspace


def halrtc_mm(db: FaceDatabase, variance: float = 0.95, alternations: int = 8, rounds: int = 3,
              rho: float = RHO, scale: bool = False, **halrtc_options) -> torch.Tensor:
    """HaLRTC+MM (paper section 5.2): the corrupt slots completed with a multilinear model fitted
    to their scans.

    1. :func:`halrtc` with the corrupt slots treated as missing;
    2. a :class:`~rmm_torch.model.MultilinearModel` of that tensor keeping ``variance`` of each
       mode's variance;
    3. per corrupt slot (i, e) with a scan: start at the slot's own training coefficients
       (U_id[i], U_exp[e]), a rigid (``scale``: similarity) alignment of its landmarks to the
       scan's, then ``alternations`` rounds of fitting the identity coefficients with the
       expression fixed and the reverse (the model is linear in each), each a MAP fit
       (:func:`rmm_torch.scans.fit_subspace`, ``rounds`` of ICP; point-to-point in the first half
       of the alternations, point-to-plane after; prior: the training coefficients' spread).

    Returns:
        [d2, d3, n, 3]: registered slots unchanged, missing slots from HaLRTC, corrupt slots the fits.
    Raises:
        DataError: a corrupt slot's scan has fewer than 3 landmarks, or the database has no
            template landmark indices.
    """
    completed = halrtc(db, **halrtc_options)
    if not db.scans:
        return completed
    if db.landmark_indices is None:
        raise DataError(f"{db.source}: halrtc_mm needs template landmark indices to align the scans")
    model = MultilinearModel.from_tensor(completed, db.faces, variance=variance)
    mean_id, std_id, mean_exp, std_exp = model.coefficient_distribution()
    core = model.core
    for (i, e), scan in sorted(db.scans.items()):
        prepared = PreparedScan(scan)
        w_id, w_exp = model.U_id[i].clone(), model.U_exp[e].clone()
        start = model(w_id, w_exp)
        transform = landmark_alignment(prepared, start[db.landmark_indices], db.slot_name(i, e), scale)
        for a in range(alternations):
            options = dict(tangential_weight=1.0 if 2 * a < alternations else 0.0,
                           landmark_indices=db.landmark_indices)
            basis = torch.einsum("pqvc,q->pvc", core, w_exp)  # shape = mean + w_id . basis
            fit = fit_subspace(prepared, model.mean + torch.einsum("pvc,p->vc", basis, mean_id), basis,
                               std_id ** 2, transform, rounds, rho, **options)
            w_id, transform = mean_id + fit.coefficients, fit.transform
            basis = torch.einsum("pqvc,p->qvc", core, w_id)
            fit = fit_subspace(prepared, model.mean + torch.einsum("qvc,q->vc", basis, mean_exp), basis,
                               std_exp ** 2, transform, rounds, rho, **options)
            w_exp, transform = mean_exp + fit.coefficients, fit.transform
        completed[i, e] = fit.shape.to(completed.dtype)
    return completed
