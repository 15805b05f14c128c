"""Semantic correspondence: threshold-accepting relabelling of each identity's expressions (paper
Algorithm 2, rmm-spec section 7), evaluated on the Gram matrix of the centred shapes.

- :mod:`.settings`: :class:`RelabelSettings`;
- :mod:`.energy`: E_C of one identity's labelling with the others fixed (cheap candidates);
- :mod:`.search`: assignment candidates, transposition descent, threshold accepting, group moves;
- :mod:`.misfit`: the misfit rule's measure (distance to the other identities' median expressions);
- :mod:`.passes`: one pass over all identities and its evidence rules;
- :mod:`.stage`: the stage that repeats passes until the labels settle.
"""
from .energy import ConsistentIdentityEnergy, IdentityEnergy, labelled_compactness, labelled_covariances, virtual_shapes
from .passes import IdentityChange, PassReport, anchor_to_inputs, relabel_pass, settle_missing
from .search import assignment_candidates, group_moves, neighbour, threshold_accepting, transposition_descent
from .settings import RelabelSettings

__all__ = ["ConsistentIdentityEnergy", "IdentityEnergy", "labelled_compactness", "labelled_covariances",
           "virtual_shapes", "IdentityChange", "PassReport", "anchor_to_inputs", "relabel_pass", "settle_missing",
           "assignment_candidates", "group_moves", "neighbour", "threshold_accepting", "transposition_descent",
           "RelabelSettings"]
