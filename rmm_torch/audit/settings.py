"""Settings of the registered-shape audit (docs/audit.md)."""
from __future__ import annotations

from dataclasses import dataclass

from ..settings import setting

#: what the audit does with the shapes it finds suspect
SUSPECT_ACTIONS = ("report", "missing", "corrupt", "off")


@dataclass
class AuditSettings:
    """The audit of the registered shapes, after relabelling."""

    suspects: str = setting("report", "suspect registrations: report them, complete them as missing, treat them as "
                                      "corrupt scans of their slot (corrupt), or no audit (off)",
                            choices=SUSPECT_ACTIONS)
