"""The registered-shape audit: which registered shapes the others contradict (failed
registrations, ``suspect``), which only slid over their surface (``drifted``), and which are
``ok``.

- :mod:`.regions`: the template's face regions (forehead, eyes, nose, cheeks, mouth, chin);
- :mod:`.scores`: the two tests' distances and robust scores (pure tensor functions);
- :mod:`.audit`: :func:`audit_registered` and :class:`AuditReport`;
- :mod:`.settings`, :mod:`.stage`: the stage after relabelling and what it does with suspects.
"""
from .audit import SUSPECT_Z, VERDICTS, AuditReport, audit_registered
from .regions import REGION_NAMES, FaceRegions, face_regions
from .scores import robust_z, span_residuals, usual_ratio

__all__ = ["SUSPECT_Z", "VERDICTS", "AuditReport", "audit_registered", "REGION_NAMES", "FaceRegions",
           "face_regions", "robust_z", "span_residuals", "usual_ratio"]
