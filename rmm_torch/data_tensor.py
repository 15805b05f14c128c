"""The data tensor as torch state (the design card's "data tensor held as torch parameters with
masks"): one contiguous tensor of all shapes, the masks of registered, corrupt and missing slots as
buffers, and each unregistered slot's shape a leaf ``nn.Parameter`` viewing its row."""
from __future__ import annotations

from typing import List

import torch
from torch import nn

from .database import Slot



class DataTensor(nn.Module):
    """The data tensor [d2, d3, d1] (d1 = 3n) as torch state.

    Buffers: ``values`` [d2, d3, d1], every slot's current shape (the registered slots' are the
    input, constant except that the vertex-correspondence step writes their re-parametrised
    geometry); masks ``registered``, ``corrupt``, ``missing`` bool [d2, d3]. Parameters:
    ``unknown`` (one [d1] leaf per unregistered slot, in slot order, :attr:`unknown_slots`), each a
    view of its row of ``values``: an optimiser stepping a parameter writes the tensor itself, so
    there is no second copy. :meth:`forward` gives the tensor differentiably in the parameters.
    """

    def __init__(self, initial: torch.Tensor, registered: torch.Tensor, corrupt: torch.Tensor, copy: bool = True):
        """``copy=False``: ``values`` is ``initial`` itself (a contiguous tensor the caller gives
        up: the pass then writes into it), not a copy of the data's size."""
        super().__init__()
        d2, d3 = registered.shape
        values = initial.detach().reshape(d2, d3, -1)
        self.register_buffer("values", values.clone() if copy or not initial.is_contiguous() else values)
        self.register_buffer("registered", registered.clone().bool())
        self.register_buffer("corrupt", corrupt.clone().bool())
        self.register_buffer("missing", ~self.registered & ~self.corrupt)
        self.unknown_slots: List[Slot] = [tuple(s) for s in (~self.registered).nonzero().tolist()]
        self._index = {s: k for k, s in enumerate(self.unknown_slots)}
        self.unknown = nn.ParameterList([nn.Parameter(self.values[i, e]) for i, e in self.unknown_slots])

    def parameter(self, i: int, e: int) -> nn.Parameter:
        """The parameter [d1] of unregistered slot (i, e) (a view of ``values[i, e]``)."""
        return self.unknown[self._index[(i, e)]]

    def forward(self) -> torch.Tensor:
        """[d2, d3, d1] the tensor, differentiable in the unknown shapes' parameters."""
        if not self.unknown_slots:
            return self.values.clone()
        index = torch.tensor(self.unknown_slots, device=self.values.device).T
        return torch.index_put(self.values.detach(), (index[0], index[1]), torch.stack(list(self.unknown)))

    @property
    def shapes(self) -> torch.Tensor:
        """[d2, d3, n, 3] the current shapes, a view of ``values`` (writing it writes the tensor)."""
        d2, d3, d1 = self.values.shape
        return self.values.view(d2, d3, d1 // 3, 3)

    def _apply(self, fn, recurse=True):
        # .to() / .double() convert buffers and parameters separately: make the parameters views again
        super()._apply(fn, recurse)
        for (i, e), p in zip(self.unknown_slots, self.unknown):
            p.data = self.values[i, e]
        return self
