"""Semantic correspondence: threshold-accepting relabelling of each identity's expressions (paper
Algorithm 2, rmm-spec section 7), evaluated on the Gram matrix of the centred shapes.

- :mod:`.energy`: E_C of one identity's labelling with the others fixed (cheap candidates);
- :mod:`.search`: assignment candidates, transposition descent, threshold accepting, group moves;
- :mod:`.misfit`: the misfit rule's measure (distance to the other identities' median expressions);
- :mod:`.passes`: one pass over all identities and its evidence rules (:class:`RelabelSettings`).

The stage that repeats passes until the labels settle is :mod:`rmm_torch.stages.relabelling`.
"""
from ..database import to_input_order
from ..metrics import restored_fraction
from .energy import (ConsistentIdentityEnergy, IdentityEnergy, centred_gram, labelled_compactness,
                     labelled_covariances, virtual_shapes)
from .passes import IdentityChange, PassReport, RelabelSettings, relabel_pass
from .search import assignment_candidates, group_moves, neighbour, threshold_accepting, transposition_descent

__all__ = ["ConsistentIdentityEnergy", "IdentityEnergy", "centred_gram", "labelled_compactness",
           "labelled_covariances", "virtual_shapes", "IdentityChange", "PassReport", "RelabelSettings",
           "relabel_pass", "assignment_candidates", "group_moves", "neighbour", "threshold_accepting",
           "transposition_descent", "to_input_order", "restored_fraction"]
