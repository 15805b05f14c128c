"""What a fit achieved, as the CLI reports it and a Python user can have it: :func:`evaluate`
(metrics.json: model quality, every stage's report, and errors against the truth when it is known)
and :func:`summary` (the run summary's lines)."""
from __future__ import annotations

from typing import List, Optional

import torch

from .database import FaceDatabase
from .metrics import (completion_errors, correspondence_errors, estimate_agreement, model_quality,
                      relabelling_outcome)
from .report import error_cdf
from .trainer import RMMResult


def evaluate(result: RMMResult, db: FaceDatabase, truth: Optional[torch.Tensor] = None,
             true_permutation: Optional[torch.Tensor] = None, samples: int = 2000, seed: int = 0) -> dict:
    """metrics.json's content for the fit ``result`` of the input database ``db``: the model's
    quality (``samples`` specificity samples, seeded by ``seed``), every stage's report in the order
    they ran (``stages``), the result's ``permutation`` when relabelling ran; and against ``truth``
    [d2, d3, n, 3] (input labelling) when it is known, the completion error of the unknown slots,
    the registered shapes' correspondence error where the fit moved them, and with
    ``true_permutation`` the relabelling's outcome."""
    metrics = {"database": db.describe(), "estimator": result.estimator, **model_quality(result.shapes, samples, seed),
               "stages": [{"stage": name, "seconds": result.stage_seconds.get(name),
                           "peak_memory_mb": result.stage_peak_mb.get(name), **report.as_dict()}
                          for name, report in result.stages]}
    if any(name == "relabel" for name, _ in result.stages):
        metrics["permutation"] = result.permutation.tolist()
        if true_permutation is not None:
            # a corrupt input's scan is evidence of its label: judged like a registered one
            metrics["relabelling_outcome"] = relabelling_outcome(result.permutation, true_permutation, ~db.missing)
    if truth is not None:
        metrics.update(truth_errors(result, db, truth))
    return metrics


def truth_errors(result: RMMResult, db: FaceDatabase, truth: torch.Tensor) -> dict:
    """The result's errors against ``truth`` [d2, d3, n, 3] (input labelling): the registered shapes'
    correspondence error where the fit moved them, and the unknown slots' completion error."""
    out = {}
    estimate = result.in_input_order()
    d2 = db.num_identities
    # identity by identity: boolean indexing of the whole tensor would copy the data twice
    if not all(torch.equal(estimate[i][db.registered[i]], db.shapes[i][db.registered[i]]) for i in range(d2)):
        corr = correspondence_errors(estimate, db.shapes, truth, db.registered, db.faces)
        out["correspondence_error_mm"] = {"before": corr["before"], "after": corr["after"],
                                          "surface_distance": corr["surface"],
                                          "mean_before": sum(corr["before"]) / len(corr["before"]),
                                          "mean_after": sum(corr["after"]) / len(corr["after"])}
    unknown = ~db.registered
    if unknown.any():
        out["completion_error_mm"] = completion_errors(estimate, truth, unknown)
        out["completion_error_cdf"] = error_cdf((estimate[unknown] - truth[unknown]).norm(dim=-1).numpy())
    if result.estimated_errors:
        out["error_estimates_vs_truth"] = estimate_agreement(result.estimated_errors, estimate, truth)
    return out


def summary(result: RMMResult, db: FaceDatabase, metrics: Optional[dict] = None) -> List[str]:
    """The run summary: what each stage decided, and with ``metrics`` (:func:`evaluate`'s) the truth's
    verdicts when it was known."""
    metrics = metrics or {}
    estimator = result.estimator
    if result.history:  # the shape-wise pass refined the estimate (paper mode, or refine_missing / scans)
        estimator += f" + the shape-wise pass ({len(result.history)} outer iterations)"
    lines = [f"rmm_torch: {db.describe()}", f"  estimator: {estimator}"]
    if result.validation is not None:
        lines.append(f"  self-validated median completion error: {result.validation.estimated_median_error:.2f} mm")
    if "completion_error_mm" in metrics:
        lines.append(f"  true median completion error: {metrics['completion_error_mm']['median']:.2f} mm")
    if result.scan_fit_choice is not None:
        c = result.scan_fit_choice
        lines.append(f"  scan fit: {c['chosen']} (chosen by self-validation on {len(c['probes'])} simulated scans: "
                     + ", ".join(f"{m} {v:.2f} mm" for m, v in c["median_mm"].items()) + ")")
    if result.correspondence is not None:
        rep = result.correspondence
        lines.append(f"  vertex correspondence: {rep.skipped}" if rep.skipped else
                     f"  vertex correspondence: {len(rep.moved)} of {len(rep.disagreement)} registered shapes slid "
                     f"towards their predictions in {len(rep.iterations)} iterations")
    if "correspondence_error_mm" in metrics:
        lines.append("  true correspondence error of the registered shapes: {mean_before:.2f} -> {mean_after:.2f} mm"
                     .format(**metrics["correspondence_error_mm"]))
    if result.relabelling:
        lines += _relabelling_lines(result, db, metrics)
    if result.audit is not None:
        lines += _audit_lines(result.audit)
    if result.error_estimates is not None and result.estimated_errors:
        lines += _estimate_lines(result.error_estimates, metrics)
    if result.stage_seconds:
        peaks = result.stage_peak_mb
        lines.append("  stages (seconds, peak resident memory): " + ", ".join(
            f"{name} {s:.1f} s" + (f" {peaks[name]:.0f} MB" if name in peaks else "")
            for name, s in result.stage_seconds.items()))
    return lines


def _relabelling_lines(result: RMMResult, db: FaceDatabase, metrics: dict) -> List[str]:
    changed = sorted({c.identity for rep in result.relabelling for c in rep.changes if c.accepted})
    skipped = next((rep.skipped for rep in result.relabelling if rep.skipped), "")
    lines = [f"  relabelling: {skipped}" if skipped else f"  relabelled identities: {len(changed)} of {db.num_identities}"]
    held = sorted({i for rep in result.relabelling for i, _ in rep.left_alone} - set(changed))
    if held:
        lines.append(f"  left alone: {len(held)} {'identity' if len(held) == 1 else 'identities'} for which E_C "
                     f"preferred other labels that the shapes do not support (E_C cannot tell at this size; "
                     f"metrics.json 'left_alone')")
    if "relabelling_outcome" in metrics:
        lines.append("  against the truth: {restored} of {permuted} permuted identities restored, "
                     "{correct_changed} of {correct} correctly labelled ones changed"
                     .format(**metrics["relabelling_outcome"]))
    return lines


#: the run summary names at most this many suspects (metrics.json lists them all)
SUMMARY_SUSPECTS = 5
#: and at most this many completed shapes by their estimated error, the largest first
SUMMARY_ESTIMATES = 3


def _estimate_lines(estimates, metrics: dict) -> List[str]:
    values = sorted(estimates.estimates.items(), key=lambda kv: -kv[1])
    median = sorted(v for _, v in values)[len(values) // 2]
    worst = ", ".join(f"{estimates.names[s].rsplit('.', 1)[0]} {v:.2f} mm" for s, v in values[:SUMMARY_ESTIMATES])
    lines = [f"  estimated errors of the {len(values)} completed shapes: median {median:.2f} mm; largest: {worst}"]
    if "error_estimates_vs_truth" in metrics:
        vs = metrics["error_estimates_vs_truth"]
        lines.append(f"  estimates against the truth: Spearman {vs['spearman']:.2f}, median estimate / truth "
                     f"{vs['median_ratio']:.2f}")
    return lines


def _audit_lines(audit) -> List[str]:
    if audit.skipped:
        return [f"  audit: {audit.skipped}"]
    drifted = sum(1 for v in audit.verdicts.values() if v == "drifted")
    suspects = audit.suspects
    what = {"report": "reported", "missing": "completed as missing", "corrupt": "fitted as scans"}[audit.action]
    lines = [f"  audit of {len(audit.verdicts)} registered shapes: {len(suspects)} suspect ({what}), {drifted} drifted"]
    lines += [f"  suspect registration: {audit.describe(s)}" for s in suspects[:SUMMARY_SUSPECTS]]
    if len(suspects) > SUMMARY_SUSPECTS:
        lines.append(f"  ... and {len(suspects) - SUMMARY_SUSPECTS} more (metrics.json, stage 'audit')")
    return lines
