"""Benchmarks try other values of a stage's tuned constants (UPPER_CASE module constants, read at
call time) the way tests do, by setting them on the modules whose code reads them."""
from __future__ import annotations

import importlib
from typing import List, Sequence


def set_constant(modules: Sequence[str], name: str, value) -> List[str]:
    """Set constant ``name`` on every one of ``modules`` that holds it (its own module and those that
    import it by name), so that all code reading it sees ``value``; returns those modules' names.
    Raises ``SystemExit`` naming the modules when none does."""
    holders = [m for m in modules if hasattr(importlib.import_module(m), name)]
    if not holders:
        raise SystemExit(f"no constant {name} in {', '.join(modules)}")
    for module_name in holders:
        setattr(importlib.import_module(module_name), name, value)
    return holders
