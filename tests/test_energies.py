import numpy as np
import torch

from rmm_torch.energies import GramCache, ShapeCompactness, Smoothness, bilaplacian_operator, compactness, smoothness
from rmm_torch.geometry import mesh_boundary_vertices
from rmm_torch.synthetic import builtin_face_model


def naive_slot_energy(X, i, j):
    """Deliberately naive: write y into a copy, recentre, rebuild both covariances."""
    def f(y):
        Z = X.clone()
        Z[i, j] = y.reshape(-1)
        c = Z - Z.mean(dim=(0, 1))
        d2, d3, d1 = Z.shape
        D2 = torch.zeros(d2, d2, dtype=Z.dtype)
        D3 = torch.zeros(d3, d3, dtype=Z.dtype)
        for a in range(d2):
            for b in range(d2):
                D2[a, b] = sum(c[a, e] @ c[b, e] for e in range(d3)) / d3
        for e in range(d3):
            for f_ in range(d3):
                D3[e, f_] = sum(c[a, e] @ c[a, f_] for a in range(d2)) / d2
        return (torch.logdet(D2 + 0.01 * torch.eye(d2)) / d2 + torch.logdet(D3 + 0.01 * torch.eye(d3)) / d3)
    return f


def random_tensor(d2=5, d3=4, d1=18, seed=0):
    g = torch.Generator().manual_seed(seed)
    return 100 + 10 * torch.randn(d2, d3, d1, generator=g)


def test_fast_equals_naive_value_and_gradient():
    X = random_tensor()
    cache = GramCache(X)
    for (i, j) in [(0, 0), (2, 3), (4, 1)]:
        fast = ShapeCompactness(cache, i, j)
        naive = naive_slot_energy(X, i, j)
        y = (X[i, j] + torch.randn(X.shape[2])).requires_grad_(True)
        v_fast = fast(y)
        g_fast, = torch.autograd.grad(v_fast, y)
        v_naive = naive(y)
        g_naive, = torch.autograd.grad(v_naive, y)
        assert abs(float(v_fast - v_naive)) <= 1e-10 * abs(float(v_naive))
        assert torch.allclose(g_fast, g_naive, rtol=1e-10, atol=1e-14)
        v_an, g_an = fast.value_and_grad(y.detach())
        assert abs(v_an - float(v_naive)) <= 1e-10 * abs(float(v_naive))
        assert torch.allclose(g_an, g_naive, rtol=1e-9, atol=1e-14)


def test_cache_update_tracks_full_recompute():
    X = random_tensor(seed=1)
    cache = GramCache(X)
    y = X[1, 2] + 5
    cache.update(1, 2, y)
    X2 = X.clone()
    X2[1, 2] = y
    assert torch.allclose(cache.data(), X2)
    assert abs(float(compactness(cache.data()) - compactness(X2))) < 1e-12
    fast = ShapeCompactness(cache, 3, 0)
    assert abs(float(fast(X2[3, 0]) - compactness(X2))) < 1e-10
    others = torch.cat([X2.reshape(-1, X2.shape[2])[:3 * X2.shape[1]], X2.reshape(-1, X2.shape[2])[3 * X2.shape[1] + 1:]])
    assert torch.allclose(cache.excluded_mean(3, 0), others.mean(0))
    # many updates: the incrementally kept Gram matrix and row sums match a direct computation
    g = torch.Generator().manual_seed(3)
    for k in range(40):
        i, e = k % X.shape[0], (3 * k) % X.shape[1]
        X2[i, e] = X2[i, e] + torch.randn(X.shape[2], generator=g, dtype=X.dtype)
        cache.update(i, e, X2[i, e])
    Xr = (X2 - cache.reference).reshape(-1, X.shape[2])
    assert torch.allclose(cache.G, Xr @ Xr.T, rtol=1e-12, atol=1e-9)
    assert torch.allclose(cache.R, Xr @ Xr.sum(0), rtol=1e-12, atol=1e-9)
    # E_C from the kept inner products (no copy of the data) equals the direct one, after moves
    # that changed the mean
    assert abs(float(cache.compactness()) - float(compactness(X2))) < 1e-9
    assert abs(float(cache.compactness(0.5, 2.0)) - float(compactness(X2, 0.5, 2.0))) < 1e-9


def test_gradcheck_energies():
    X = random_tensor(d2=3, d3=3, d1=6, seed=2)
    fast = ShapeCompactness(GramCache(X), 1, 1)
    y = (X[1, 1] + 1).requires_grad_(True)
    assert torch.autograd.gradcheck(fast, (y,))
    src = builtin_face_model(grid=6)
    op = bilaplacian_operator(torch.from_numpy(src.faces), 36)
    ref = torch.sparse.mm(op, torch.from_numpy(src.mean))
    v = (torch.from_numpy(src.mean) + torch.randn(36, 3)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: smoothness(x, op, ref, 1.0), (v,))
    val, grad = Smoothness(op).value_and_grad(v.detach(), ref)
    auto, = torch.autograd.grad(smoothness(v, op, ref, 1.0), v)
    assert torch.allclose(grad, auto) and abs(val - float(smoothness(v, op, ref, 1.0))) < 1e-12
    # the summed-gradient form the L-BFGS energies use: add_to + weight * dE/dv, inputs untouched
    other = torch.randn(36, 3)
    kept = other.clone()
    val2, summed = Smoothness(op).value_and_grad(v, ref, add_to=other, weight=20.0)  # v requires grad
    assert val2 == val and torch.allclose(summed, other + 20.0 * auto) and torch.equal(other, kept)
    assert not summed.requires_grad
    # fast E_C on an input that requires grad: the closed form, no graph, same numbers as without
    value_rg, grad_rg = fast.value_and_grad(y)
    value_plain, grad_plain = fast.value_and_grad(y.detach())
    assert value_rg == value_plain and torch.equal(grad_rg, grad_plain) and not grad_rg.requires_grad


def test_bilaplacian_matches_stencil_definition():
    src = builtin_face_model(grid=7)
    n = 49
    faces = src.faces
    nbrs = [set() for _ in range(n)]
    for a, b, c in faces:
        for p, q in ((a, b), (b, c), (c, a)):
            nbrs[p].add(q)
            nbrs[q].add(p)
    x = np.random.default_rng(0).normal(size=(n, 3))
    U = np.array([np.mean([x[r] for r in nbrs[p]], 0) - x[p] for p in range(n)])
    U2 = np.array([np.mean([U[r] for r in nbrs[p]], 0) - U[p] for p in range(n)])
    boundary = mesh_boundary_vertices(faces, n)
    excluded = boundary | np.array([any(boundary[r] for r in nbrs[p]) for p in range(n)])
    op = bilaplacian_operator(torch.from_numpy(faces), n)
    got = torch.sparse.mm(op, torch.from_numpy(x)).numpy()
    assert np.allclose(got[~excluded], U2[~excluded], atol=1e-12)
    assert np.all(got[excluded] == 0)
    assert excluded.sum() == 49 - 9  # 7x7 grid: only the inner 3x3 block keeps a term
