"""A scan fit's landmarks: which template points the scan's landmarks are, the left/right check,
and their noise estimated from the landmark-only fit.

The noise is estimated, not assumed: a detector's landmarks are 2-3 mm off, hand-placed ones
under 1 mm, and the weight a landmark deserves against the point-to-plane data differs by ten
between them. Each landmark's leave-one-out residual of the linearised landmark-only fit (the
hat-matrix identity r_loo = (I - H_ll)^-1 r_l, exact for the linear problem) measures how far it
lies from where the other landmarks and the model put it: noise plus what the model cannot
represent, which is what its weight should say. Measured in docs/fitting.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import torch

from ..database import Scan
from ..errors import DataError
from ..landmarks import CONVENTIONS, LandmarkSet, as_landmark_set
from ..model import MultilinearModel

#: the mirrored labels must fit at most this share of the given labels' RMS to stop the fit: with
#: correct labels the mirror fits several times worse (a face turned round has its depth inverted),
#: with swapped ones several times better (docs/fitting.md, "Left and right")
MIRROR_RATIO = 0.5
#: the mirror check needs this many landmarks with their partner present, off the midline
MIRROR_MIN_PAIRS = 2
#: the estimated landmark noise is at least this (mm): a fit to 3 perfect landmarks says 0
NOISE_FLOOR_MM = 0.3
#: median of a chi-square with 3 degrees of freedom: |r|^2 = sigma^2 chi2_3 for Gaussian 3-D noise
_CHI2_3_MEDIAN = 2.366


@dataclass
class ScanLandmarks:
    """The landmarks a scan fit uses and holds out.

    points: the template points of the used landmarks that the scan has ([l] of a LandmarkSet);
    positions [l, 3]: their scan positions; held_points / held_positions: the same for the
    held-out ones (None when none).
    """

    points: LandmarkSet
    positions: torch.Tensor
    held_points: Optional[LandmarkSet]
    held_positions: Optional[torch.Tensor]


def resolve_set(model: MultilinearModel, scan: Scan, landmarks) -> Optional[LandmarkSet]:
    """The template points of the scan's landmark rows: ``landmarks`` (a LandmarkSet, vertex ids or
    a convention name), or the model's set, narrowed to a convention of the scan's row count."""
    n = model.num_vertices
    if scan.landmarks is None:
        return None
    rows = scan.landmarks.shape[0]
    if isinstance(landmarks, str):
        base = model.landmark_set
        if base is None:
            raise DataError(f"{scan.name}: the model carries no landmark points to take '{landmarks}' from")
        lset = base.convention(landmarks, f"the model's landmarks ({landmarks})")
    elif landmarks is not None:
        lset = as_landmark_set(landmarks, n, f"{scan.name}: landmarks")
    else:
        lset = model.landmark_set
        if lset is not None and len(lset) != rows:
            for name, names in CONVENTIONS.items():
                if len(names) == rows:
                    lset = lset.convention(name, f"the model's landmarks ({name}, for {rows} scan landmarks)")
                    break
    if lset is None:
        return None
    if len(lset) != rows:
        raise DataError(f"{scan.name}: {rows} landmarks but the landmark set has {len(lset)} points")
    return lset


def split_landmarks(lset: LandmarkSet, scan: Scan, hold_out: Sequence[str], device, dtype) -> Optional[ScanLandmarks]:
    """The present landmarks, split into used and held out (``hold_out``: names of the set)."""
    unknown = [h for h in hold_out if h not in lset.names]
    if unknown:
        raise DataError(f"{scan.name}: hold_out names {unknown[:5]} are not in the landmark set")
    present = torch.isfinite(scan.landmarks).all(1)
    held = torch.tensor([nm in set(hold_out) for nm in lset.names], dtype=torch.bool)
    use, out = present & ~held, present & held
    if not bool(use.any()):
        return None
    pick = lambda mask: lset.subset([nm for nm, m in zip(lset.names, mask.tolist()) if m])  # noqa: E731
    pos = scan.landmarks.to(device, dtype)
    return ScanLandmarks(pick(use), pos[use], pick(out) if bool(out.any()) else None,
                         pos[out] if bool(out.any()) else None)


def mirror_check(lms: ScanLandmarks, landmark_only_rms: Callable[[LandmarkSet, torch.Tensor], float],
                 scan_name: str) -> Optional[dict]:
    """Stop with a one-line :class:`DataError` where the landmarks fit the model far better with
    left and right exchanged. ``landmark_only_rms(points, positions)``: the RMS (mm) of a
    landmark-only fit of the model to those positions (the model absorbs the expression, which a
    rigid mean face would not: an open mouth alone puts it 15 mm off). Returns both RMS, or None
    where too few landmarks have their partner; ``ambiguous``: the swapped labels fit better, not
    clearly (the caller lets the scan decide)."""
    points = lms.points
    mirror = points.mirror_index()
    paired = int(((mirror >= 0) & (mirror != torch.arange(len(points)))).sum())
    if paired < MIRROR_MIN_PAIRS or len(points) < 4:
        return None
    ok = torch.nonzero(mirror >= 0)[:, 0]
    kept = points.subset([points.names[k] for k in ok.tolist()])
    rms = [landmark_only_rms(kept, lms.positions[ok]), landmark_only_rms(kept, lms.positions[mirror[ok]])]
    verdict = {"given_rms_mm": rms[0], "mirrored_rms_mm": rms[1], "ambiguous": rms[1] < rms[0]}
    if rms[1] <= MIRROR_RATIO * rms[0]:
        raise mirror_error(scan_name, verdict)
    return verdict


def mirror_error(scan_name: str, verdict: dict) -> DataError:
    """The one-line error of landmarks whose left and right look exchanged."""
    given, swapped = verdict["given_rms_mm"], verdict["mirrored_rms_mm"]
    how = (f"they fit the model {given / max(swapped, 1e-12):.1f}x better swapped, RMS {swapped:.1f} against "
           f"{given:.1f} mm" if given is not None else
           f"the fit fails with them as given and succeeds swapped, landmarks {swapped:.1f} mm off (median)")
    return DataError(f"{scan_name}: the landmarks look mirrored (left and right exchanged: {how}); fix the labels or "
                     "pass --mirror-landmarks (Python: mirror_landmarks=True)")


def mirrored(scan: Scan, lset: LandmarkSet) -> Scan:
    """The scan with each landmark row exchanged with its left/right partner's (rows without one kept)."""
    mirror = lset.mirror_index()
    rows = torch.where(mirror >= 0, mirror, torch.arange(len(lset)))
    return Scan(scan.vertices, scan.faces, scan.landmarks[rows], scan.name)


def leave_one_out_noise(J: torch.Tensor, r: torch.Tensor, sigma: float, prior_hess: torch.Tensor) -> Tuple[float, torch.Tensor]:
    """(sigma_hat, loo [l]): the landmarks' noise from their leave-one-out residuals.

    J [l, 3, P]: the posed landmarks' derivative at the landmark-only fit; r [l, 3] their residuals;
    sigma: the noise the fit was weighted with; prior_hess [P] the prior's diagonal Hessian (halved
    convention, as the fit's). loo [l]: |r_loo| per landmark, mm.
    """
    l, _, P = J.shape
    rows = J.reshape(3 * l, P)
    A = rows.T @ rows / sigma ** 2 + torch.diag(prior_hess)
    hat = rows @ torch.linalg.solve(A, rows.T) / sigma ** 2            # [3l, 3l]
    blocks = torch.stack([hat[3 * k:3 * k + 3, 3 * k:3 * k + 3] for k in range(l)])  # [l, 3, 3]
    eye = torch.eye(3, dtype=J.dtype, device=J.device)
    loo = torch.linalg.solve((1 + 1e-9) * eye - blocks, r[..., None])  # leverage < 1 with a prior
    loo = loo[..., 0].norm(dim=1)
    sigma_hat = float((loo.pow(2).median() / _CHI2_3_MEDIAN).sqrt())
    return max(sigma_hat, NOISE_FLOOR_MM), loo
