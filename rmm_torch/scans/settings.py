"""Settings of the corrupt scans (docs/scans.md measures each choice)."""
from __future__ import annotations

from dataclasses import dataclass

from ..energies.data_term import RHO
from ..settings import setting
from .alignment import ICP_ITERATIONS

FIT_METHODS = ("subspace", "model", "both")


@dataclass
class ScanSettings:
    """How corrupt slots use their scans (docs/scans.md measures each choice)."""

    rho: float = setting(RHO, "E_D's truncation radius, ICP's rejection distance and the fits' pairing radius (mm)",
                         gt=0.0)
    scale: bool = setting(False, "fit a scale in the landmark alignment (a similarity, as the paper); false: rigid, "
                                 "for model and scans both in mm")
    icp_iterations: int = setting(ICP_ITERATIONS, "rigid ICP steps after the alignment and before each shape-wise "
                                                  "visit of a corrupt slot (original: 20)", ge=0)
    fit: bool = setting(True, "fit each corrupt slot's estimate to its scan (fit_method); not in the paper")
    fit_method: str = setting("auto", "auto (chosen by self-validation on simulated scans of the database's own "
                                      "faces), subspace, model or both", choices=("auto",) + FIT_METHODS)
    surface: bool = setting(False, "then fit the slot's surface to the scan by a smooth displacement field")
    frame: str = setting("auto", "where the scan's coordinates are: model (the database's frame), scan (its own; "
                                 "the fit is mapped back) or auto", choices=("auto", "model", "scan"))
    refine: bool = setting(False, "also run the shape-wise E_C + w_D E_D + w_R E_R pass on fitted corrupt slots")
