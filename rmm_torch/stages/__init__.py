"""The stages of :meth:`rmm_torch.RMMTrainer.fit`, in pipeline order, each with its settings class:

1. :mod:`.initial`: initial estimate of the unregistered slots (the estimator registry);
2. :mod:`.relabelling`: relabelling passes until the labels settle;
3. :mod:`.scans`: landmark alignment, ICP and the subspace fit of the corrupt slots;
4. :mod:`.shapewise`: the shape-wise L-BFGS pass (paper Algorithm 1) over the data tensor, with the
   vertex-correspondence step for registered slots.
"""
