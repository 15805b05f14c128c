"""Which scan fit pays on a database (``scans.fit_method: auto``): self-validation on simulated scans
of its own registered shapes."""
from __future__ import annotations

import dataclasses
import logging
import time
from typing import Dict, List, Optional

import numpy as np
import torch

from ..completion.estimators import Estimator, complete, registered_gram
from ..completion.validation import validation_identities
from ..database import FaceDatabase, Slot
from ..errors import DataError
from ..synthetic import with_simulated_scan
from .fit import fit_slot, fit_tools, prepare_scans
from .settings import ScanSettings


log = logging.getLogger(__name__)

#: the fits the self-validation chooses among (the model fit alone, "model", lost to "both" wherever
#: the model fit paid; docs/scans.md)
CANDIDATES = ("subspace", "both")
#: registered shapes hidden in turn and given a simulated scan
PROBES = 6
#: the probes are drawn from a seeded subset of at most this many slots (whole identities)
MAX_SHAPES = 400


def choose_fit_method(db: FaceDatabase, estimator: Optional[Estimator], settings: ScanSettings, seed: int
                      ) -> dict:
    """Self-validation of the scan fit (``scans.fit_method: auto``): which of
    :data:`CANDIDATES` reconstructs *this database's* faces best from scans of them.

    Up to :data:`PROBES` registered shapes (seeded, spread over identities and expressions; on a
    seeded subset of at most :data:`MAX_SHAPES` slots, whole identities) are each hidden in turn,
    completed by ``estimator`` (the initial estimate's; None: additive) from the other registered
    shapes, given a scan simulated from the hidden shape (:func:`rmm_torch.synthetic.simulate_scan`)
    and fitted by each candidate; the database's own corrupt scans are not read. Each probe's error
    is the median valid-region error; the candidate with the lowest median over the probes of
    log(its error / the best candidate's error on that probe) wins (paired: the probes' own
    difficulty varies 5x), the first candidate on a tie. A candidate that cannot fit gets None
    errors and is not chosen.

    Returns ``{"chosen", "fit_method", "errors_mm": {candidate: [per probe]}, "median_mm",
    "median_log_ratio_to_best", "probes": [slot names], "seconds"}``; with no usable probe, the
    first candidate and empty errors.
    """
    t0 = time.perf_counter()
    options = {m: dataclasses.replace(settings, fit_method=m) for m in CANDIDATES}
    ids = validation_identities(db.registered, MAX_SHAPES, seed)
    sub = dataclasses.replace(db, scans={}) if ids is None else dataclasses.replace(
        db, shapes=db.shapes[ids], registered=db.registered[ids], scans={},
        names=None if db.names is None else [db.names[i] for i in ids.tolist()])
    errors, names = _probe_errors(sub, estimator or Estimator("additive"), settings, options, _probes(sub, seed),
                                  np.random.default_rng(seed + 31337))
    out = _decide(errors, names, list(options), db.source)
    out = {"chosen": out["chosen"], "fit_method": options[out["chosen"]].fit_method, "errors_mm": errors,
           **{k: v for k, v in out.items() if k != "chosen"}, "probes": names, "seconds": time.perf_counter() - t0}
    if "median_log_ratio_to_best" in out:
        medians = out["median_mm"]
        log.info("%s: scan fit chosen by self-validation on %d simulated scans of registered shapes: %s (median "
                 "error %s; %.1f s)", db.source, len(names), out["chosen"],
                 ", ".join(f"{m} {medians[m]:.3f} mm" if m in medians else f"{m} unusable" for m in options),
                 out["seconds"])
    return out


def _probes(sub: FaceDatabase, seed: int) -> List[Slot]:
    """Up to PROBES seeded registered slots, distinct identities and expressions first."""
    gen = torch.Generator().manual_seed(seed + 7919)
    order = [tuple(s) for s in sub.registered.nonzero().tolist()]
    order = [order[k] for k in torch.randperm(len(order), generator=gen).tolist()]
    usable = [(i, e) for i, e in order if sub.registered[i].sum() > 1 and sub.registered[:, e].sum() > 1]
    probes: List[Slot] = []
    for rule in (lambda i, e: i not in {p[0] for p in probes} and e not in {p[1] for p in probes},
                 lambda i, e: i not in {p[0] for p in probes}, lambda i, e: True):
        for i, e in usable:
            if len(probes) < PROBES and (i, e) not in probes and rule(i, e):
                probes.append((i, e))
    return probes


def _probe_errors(sub: FaceDatabase, estimator: Estimator, settings: ScanSettings,
                  options: Dict[str, ScanSettings], probes: List[Slot], rng: np.random.Generator):
    """({candidate: [median error (mm) or None per usable probe]}, [usable probes' names])."""
    errors: Dict[str, List[Optional[float]]] = {m: [] for m in options}
    names = []
    for i, e in probes:
        trial, valid = with_simulated_scan(sub, i, e, rng)
        mean, gram = registered_gram(trial)  # once for the completion and the residual subspace
        estimate = complete(trial, estimator, gram)
        try:
            state = prepare_scans(trial, estimate, settings, quiet=True)
        except DataError:  # too few landmarks left by the simulated occluder
            continue
        if (i, e) not in state.scans or not valid.any():
            continue
        truth, valid = sub.shapes[i, e].to(torch.float64), torch.from_numpy(valid)
        tools_of = {}
        for name, s_m in options.items():
            if s_m.fit_method not in tools_of:
                uses_gram = s_m.fit_method != "model" and gram is not None
                tools_of[s_m.fit_method] = fit_tools(trial, estimate, s_m, quiet=True,
                                                     centred=(mean, gram) if uses_gram else None)
                if uses_gram:
                    gram = None  # consumed
            tools = tools_of[s_m.fit_method]
            if tools.empty:  # e.g. no residual subspace: this candidate cannot fit here
                errors[name].append(None)
                continue
            shape, _, _ = fit_slot(trial, estimate[i, e], i, e, state.scans[(i, e)], state.transforms[(i, e)], s_m,
                                   tools)
            errors[name].append(float((shape - truth).norm(dim=1)[valid].median()))
        del tools_of
        names.append(sub.slot_name(i, e))
    return errors, names


def _decide(errors: Dict[str, List[Optional[float]]], names: List[str], candidates: List[str], source: str) -> dict:
    """{"chosen", "median_mm"[, "median_log_ratio_to_best"]}: the lowest median paired log-ratio wins."""
    if not names:
        log.warning("%s: no registered shape could serve the scan fit's self-validation; scans.fit_method %s",
                    source, candidates[0])
        return {"chosen": candidates[0], "median_mm": {}}
    medians = {m: float(np.median([x for x in v if x is not None])) for m, v in errors.items()
               if any(x is not None for x in v)}
    if not medians:
        log.warning("%s: no scan fit candidate could fit the self-validation's scans; scans.fit_method %s",
                    source, candidates[0])
        return {"chosen": candidates[0], "median_mm": {}}
    # paired: each probe's error relative to the best candidate on that probe (probes differ by
    # 5x in difficulty, which would swamp a comparison of plain medians)
    usable = [m for m in candidates if m in medians]
    table = np.array([[errors[m][p] if errors[m][p] is not None else np.inf for m in usable]
                      for p in range(len(names))])
    table = table[np.isfinite(table.min(1))]
    regret = {m: float(np.median(np.log(np.maximum(table[:, k], 1e-9) / np.maximum(table.min(1), 1e-9))))
              for k, m in enumerate(usable)}
    chosen = min(usable, key=lambda m: (regret[m], candidates.index(m)))
    return {"chosen": chosen, "median_mm": medians, "median_log_ratio_to_best": regret}
