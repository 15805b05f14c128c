"""Synthetic face databases with known ground truth.

* :func:`builtin_face_model`: a small face-like surface (grid mesh) with smooth identity modes and
  localised expression blendshapes, shipped in code so tests and the demo need no data files.
* :func:`load_sfm`: the Surrey Face Model (``sfm_face_3448.npz``, path given by the user).
* :func:`make_database`: draws d2 identities x d3 expressions from either model, with
  identity-dependent expressions, then removes / corrupts / permutes slots at given rates.
* :func:`simulate_scan`: a corrupt scan of a known shape (resampled, occluded, noisy, misaligned);
  :func:`with_simulated_scan`: a registered slot turned into a corrupt one with such a scan.
* :func:`simulate_drift`: registered shapes whose vertices slid over their surface (:func:`drift_field`).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from .database import FaceDatabase, Scan
from .errors import DataError
from .geometry import Similarity, boundary_loops, vertex_normals
from .landmarks import IBUG68, LANDMARK_NAMES, LandmarkSet, locate_on_height_field


@dataclass
class FaceModelSource:
    """A linear shape model to draw databases from.

    mean [n, 3]; identity_basis [K, n, 3] (one standard deviation per mode);
    blendshapes [B, n, 3] additive expression offsets; faces [F, 3]; texcoords [n, 2];
    landmark_indices [13] (canonical order of LANDMARK_NAMES); ibug: the iBUG-68 points on the
    template (:class:`rmm_torch.landmarks.LandmarkSet`), for fitting scans with the field's landmarks.
    """

    mean: np.ndarray
    identity_basis: np.ndarray
    blendshapes: np.ndarray
    faces: np.ndarray
    texcoords: np.ndarray
    landmark_indices: np.ndarray
    name: str
    ibug: Optional[LandmarkSet] = None


@dataclass
class SyntheticDatabase:
    """A database plus what generated it."""

    database: FaceDatabase
    truth: torch.Tensor  # [d2, d3, n, 3] true shapes in the database's (possibly permuted) labelling
    true_permutation: torch.Tensor  # [d2, d3]: database slot (i, e) holds true expression true_permutation[i, e]
    source: str
    valid: Dict[Tuple[int, int], torch.Tensor] = field(default_factory=dict)  # corrupt slot -> bool [n] valid region
    drifted: Optional[torch.Tensor] = None  # bool [d2, d3]: registered shapes with simulated correspondence drift
    bad: Dict[Tuple[int, int], str] = field(default_factory=dict)  # registered slot -> its failed registration's kind


def builtin_face_model(grid: int = 24, identity_modes: int = 12) -> FaceModelSource:
    """A face-like height field on a grid x grid mesh (about 150 x 200 mm), deterministic."""
    rng = np.random.default_rng(1234)
    u, v = np.meshgrid(np.linspace(0, 1, grid), np.linspace(0, 1, grid), indexing="xy")
    u, v = u.ravel(), v.ravel()
    x, y = 150 * (u - 0.5), 200 * (v - 0.5)
    r2 = (x / 80) ** 2 + (y / 110) ** 2
    z = 60 * np.sqrt(np.clip(1 - r2, 0, None)) + 25 * np.exp(-(x ** 2 + (y + 5) ** 2) / (2 * 12 ** 2))
    mean = np.stack([x, y, z], 1)

    def bump(cx, cy, sx, sy):
        return np.exp(-((x - cx) ** 2 / (2 * sx ** 2) + (y - cy) ** 2 / (2 * sy ** 2)))

    basis = []
    for k in range(identity_modes):
        sd = 12.0 / (1 + k) ** 0.8  # decaying mode sizes (mm)
        field = np.zeros((x.size, 3))
        for _ in range(3):
            cx, cy = rng.uniform(-60, 60), rng.uniform(-80, 80)
            s = rng.uniform(20, 50)
            field += bump(cx, cy, s, s)[:, None] * rng.normal(size=3)
        field /= np.sqrt((field ** 2).sum(1).mean())
        basis.append(sd * field)
    basis[0] = 12.0 * np.stack([x / 75, np.zeros_like(x), np.zeros_like(x)], 1)  # face width
    basis = np.stack(basis)

    mouth = bump(0, -55, 30, 14)
    jaw = np.clip((-40 - y) / 60, 0, 1) * (r2 < 1)
    brows = bump(-25, 35, 18, 8) + bump(25, 35, 18, 8)
    corners = bump(-28, -55, 10, 10) - bump(28, -55, 10, 10)
    cheeks = bump(-40, -20, 18, 18) + bump(40, -20, 18, 18)
    zeros = np.zeros_like(x)
    blend = np.stack([
        np.stack([zeros, -18 * jaw, -4 * jaw], 1),                          # open mouth
        np.stack([-6 * corners, 6 * (mouth > 0.3) * np.abs(corners), 2 * cheeks], 1),  # smile
        np.stack([zeros, 7 * brows, 2 * brows], 1),                          # brow raise
        np.stack([8 * corners * 0.5, -3 * mouth, -3 * mouth], 1),            # mouth stretch
        np.stack([zeros, -5 * brows, -1 * brows], 1),                        # frown
        np.stack([zeros, zeros, 9 * mouth], 1),                              # pucker
    ])
    faces = []
    for r in range(grid - 1):
        for c in range(grid - 1):
            a = r * grid + c
            faces += [[a, a + 1, a + grid], [a + 1, a + grid + 1, a + grid]]
    canonical = [(-45, 30), (-12, 30), (12, 30), (45, 30), (0, 5), (-15, -10), (15, -10), (0, -22),
                 (-28, -55), (28, -55), (0, -48), (0, -62), (0, -92)]
    lmk = np.array([int(np.argmin((x - cx) ** 2 + (y - cy) ** 2)) for cx, cy in canonical])
    ibug = LandmarkSet(IBUG68, *locate_on_height_field(_builtin_ibug_xy(), mean, np.array(faces)))
    return FaceModelSource(mean, basis, blend, np.array(faces), np.stack([u, v], 1), lmk, "builtin", ibug)


def _builtin_ibug_xy() -> np.ndarray:
    """[68, 2] (x, y) mm of the iBUG-68 points on the built-in face, in the iBUG order; the
    canonical landmarks' points sit where :func:`builtin_face_model` puts the canonical 13."""
    phi = np.pi * np.arange(17) / 16
    jaw = np.stack([-68 * np.cos(phi), 25 - 117 * np.sin(phi)], 1)                 # 1-17, ear to ear by the chin
    brow = np.array([[-55, 42], [-46, 48], [-36, 50], [-26, 49], [-16, 46]], float)  # 18-22
    bridge = np.array([[0, 28], [0, 20], [0, 12], [0, 5]], float)                 # 28-31, 31 the nose tip
    nose = np.array([[-15, -10], [-8, -18], [0, -22], [8, -18], [15, -10]], float)  # 32-36, 34 subnasal
    eye = np.array([[-45, 30], [-35, 35], [-22, 35], [-12, 30], [-22, 25], [-35, 25]], float)  # 37-42
    mirror_eye = eye[[3, 2, 1, 0, 5, 4]] * [-1, 1]                                 # 43-48
    outer_lip = np.array([[-28, -55], [-18, -49], [-7, -47], [0, -48], [7, -47], [18, -49], [28, -55],
                          [18, -60], [8, -62], [0, -62], [-8, -62], [-18, -60]], float)  # 49-60
    inner_lip = np.array([[-22, -55], [-7, -52], [0, -52], [7, -52], [22, -55], [7, -57], [0, -57],
                          [-7, -57]], float)                                      # 61-68
    return np.concatenate([jaw, brow, brow[::-1] * [-1, 1], bridge, nose, eye, mirror_eye, outer_lip, inner_lip])


def _sfm_ibug(mean: np.ndarray, known: Dict[int, int]) -> LandmarkSet:
    """The Surrey template's iBUG-68 points: the file's vertex ids (50 points), the inner mouth
    corners 61 and 65 a fifth of the way from the outer corners to the lips' middle, and the
    jawline on an ellipse through the chin and the eyes' height at the face's width (the frontmost
    vertex within 3 mm, seen from the front); the last two derived, so approximate."""
    ids = dict(known)
    front = lambda xy: int(np.argmax(np.where(((mean[:, :2] - xy) ** 2).sum(1) < 9.0, mean[:, 2], -np.inf)))  # noqa: E731
    for inner, outer in ((61, 49), (65, 55)):
        ids[inner] = front(mean[ids[outer], :2] + 0.2 * (mean[ids[63], :2] - mean[ids[outer], :2]))
    eyes_y = float(mean[[ids[37], ids[46]], 1].mean())
    width = 0.92 * float(np.abs(mean[:, 0]).max())
    for k in range(1, 18):
        if k not in ids:
            phi = np.pi * (k - 1) / 16
            ids[k] = front(np.array([-width * np.cos(phi), eyes_y - (eyes_y - mean[ids[9], 1]) * np.sin(phi)]))
    return LandmarkSet.from_vertices([ids[k] for k in range(1, 69)], IBUG68)


# canonical landmark -> (side, ibug-68 candidates); 'left' is the smaller x, as in the original example
_IBUG_CANONICAL = [("L", (37, 46)), ("L", (40, 43)), ("R", (40, 43)), ("R", (37, 46)), (None, (31,)),
                   ("L", (32, 36)), ("R", (32, 36)), (None, (34,)), ("L", (49, 55)), ("R", (49, 55)),
                   (None, (52,)), (None, (58,)), (None, (9,))]


def load_sfm(path, identity_modes: int = 63) -> FaceModelSource:
    """The Surrey Face Model (3448 vertices) from ``sfm_face_3448.npz``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: Surrey Face Model file does not exist")
    try:
        z = np.load(path)
        mean = z["mean"].astype(np.float64)
        n = mean.shape[0]
        basis = z["pca_basis"].astype(np.float64).T.reshape(-1, n, 3)
        sd = np.sqrt(z["pca_eigenvalues"].astype(np.float64))
        blend = z["expression_blendshapes"].astype(np.float64)
        faces = z["triangles"].astype(np.int64)
        tex = z["texcoords"].astype(np.float64)
        ids = dict(zip(z["ibug_landmark_ids"].tolist(), z["ibug_landmark_vertices"].tolist()))
    except (KeyError, ValueError, OSError) as exc:
        raise DataError(f"{path}: not a Surrey Face Model npz ({exc})") from None
    lmk = []
    for side, cands in _IBUG_CANONICAL:
        verts = [ids[c] for c in cands]
        lmk.append(verts[0] if side is None else sorted(verts, key=lambda t: mean[t, 0])[0 if side == "L" else -1])
    k_ids = min(identity_modes, basis.shape[0])
    return FaceModelSource(mean, basis[:k_ids] * sd[:k_ids, None, None], blend, faces, tex, np.array(lmk),
                           f"sfm:{path.name}", _sfm_ibug(mean, ids))


def removable_mask(registered: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Pick ``count`` registered slots to hide so every identity and expression keeps one."""
    reg = registered.copy()
    hidden = np.zeros_like(reg)
    order = rng.permutation(reg.size)
    for flat in order:
        if hidden.sum() >= count:
            break
        i, e = divmod(int(flat), reg.shape[1])
        if reg[i, e] and reg[i].sum() > 1 and reg[:, e].sum() > 1:
            reg[i, e] = False
            hidden[i, e] = True
    return hidden



def redrawn_missing(syn: "SyntheticDatabase", draws: int, seed: int = 0):
    """Yield ``draws`` pairs (database, missing bool [d2, d3]): the same faces (``syn.truth``,
    labels as given, no scans) with another seeded draw of as many missing shapes as ``syn`` has
    (:func:`removable_mask`). One draw's missing shapes are a small sample at small sizes (7 at
    12 x 6 with 10% missing); what an estimator does over the draws is what it does on these faces."""
    d2, d3 = syn.database.registered.shape
    count = int(syn.database.missing.sum())
    rng = np.random.default_rng(seed)
    for _ in range(draws):
        missing = torch.from_numpy(removable_mask(np.ones((d2, d3), bool), count, rng))
        yield dataclasses.replace(syn.database, shapes=syn.truth.clone(), registered=~missing, scans={}), missing

def _bumps(points: np.ndarray, rng: np.random.Generator, count: int, width_share: float = 0.2) -> np.ndarray:
    """[count, n] smooth Gaussian bumps over the surface ``points`` [n, 3], centred at random
    vertices, of width ``width_share`` x the face's diameter."""
    centres = points[rng.choice(points.shape[0], size=count, replace=False)]
    width = width_share * float(np.linalg.norm(points.max(0) - points.min(0)))
    return np.exp(-((points[None] - centres[:, None]) ** 2).sum(-1) / (2 * width ** 2))


def spatial_expression_variation(source: FaceModelSource, displacement: np.ndarray, W: np.ndarray, seed: int,
                                 amount: float, bumps: int = 10) -> np.ndarray:
    """The harder variant's expressions: [d2, d3, n, 3] ``displacement`` (each shape's expression
    offset from its identity's neutral) changed per identity *in space*, out of the blendshapes' span.

    - amplitude: identity i's offsets are scaled per vertex by s_i(v) = 1 + 0.5 a tanh(sum_k c_ik phi_k(v))
      (smooth bumps phi_k over the face, c ~ N(0, 1));
    - shape: identity i adds h_ie(v) = 2 mm a sum_k (Q_ik . w_e) phi_k(v) u_ik, its own way of moving
      regions in expression e (w_e the expression's blendshape mix, Q_ik ~ N(0, I), u_ik random unit
      directions): low rank across expressions, but no linear combination of the blendshapes.

    ``amount`` a = 0 returns ``displacement`` unchanged. Drawn from its own seeded stream, so the
    rest of the database is the same with or without it.
    """
    if amount <= 0:
        return displacement
    params = _spatial_parameters(source, displacement.shape[0], W, seed, bumps)
    return _apply_spatial(displacement, W, params, amount, slice(None))


def _spatial_parameters(source: FaceModelSource, identities: int, W: np.ndarray, seed: int, bumps: int = 10):
    """(phi [K, n], c [d2, K], Q [d2, K, B], u [d2, K, 3]) of :func:`spatial_expression_variation`."""
    rng = np.random.default_rng(seed + 104729)
    phi = _bumps(source.mean, rng, bumps)  # [K, n]
    c = rng.normal(size=(identities, bumps))
    Q = rng.normal(size=(identities, bumps, W.shape[1]))
    u = rng.normal(size=(identities, bumps, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    return phi, c, Q, u


def _apply_spatial(displacement: np.ndarray, W: np.ndarray, params, amount: float, ids: slice) -> np.ndarray:
    """The harder variant on the identities ``ids`` (``displacement`` holds just those)."""
    phi, c, Q, u = params
    scale = 1 + 0.5 * amount * np.tanh(np.einsum("ik,kv->iv", c[ids], phi))
    coef = np.einsum("ikb,eb->iek", Q[ids], W)  # [d2, d3, K]
    extra = 2.0 * amount * np.einsum("iek,kv,ikc->ievc", coef, phi, u[ids])
    return scale[:, None, :, None] * displacement + extra


def draw_tensor(source: FaceModelSource, identities: int, expressions: int, seed: int = 0,
                identity_dependence: float = 1.0, performance_noise: float = 0.0,
                modulating_modes: int = 4, spatial_variation: float = 0.0, dtype=np.float64) -> np.ndarray:
    """[d2, d3, n, 3] faces with identity-dependent expressions, in ``dtype``.

    Identity i = mean + basis . z_i (z_i ~ N(0, I)). Expression 0 is neutral; expression e > 0 adds
    sum_b (M_i w_e)_b blendshape_b, where w_e [B] is the expression's blendshape mix and M_i [B, B]
    is identity i's way of performing expressions:

    - **identity-driven** (``identity_dependence``): M_i = (1 + 0.25 a z_i0)(I + 0.15 a sum_k z_ik A_k)
      over the first ``modulating_modes`` identity coefficients, A_k fixed random [B, B] matrices,
      a = identity_dependence. This is the multilinear assumption (expression deformation a
      function of the identity's shape): the identity x expression interaction has low rank.
    - **performance** (``performance_noise`` p): M_i += 0.15 p R_ie with R_ie ~ N(0, 1) drawn per
      shape (how one person happened to pose one expression): unpredictable from any other shape,
      it is a floor no completion method can go below.

    ``identity_dependence=0, performance_noise=0`` gives purely additive expressions. With
    expressions - 1 <= B each expression is mostly one blendshape (full-rank expression mode);
    with more, random non-negative mixtures (low-rank expression mode).

    ``spatial_variation`` > 0 is the **harder variant** (:func:`spatial_expression_variation`):
    expressions that also differ per identity in space, outside the span of the B blendshapes.
    Evaluated a block of identities at a time (about 128 MB of float64) straight into the result.
    """
    rng = np.random.default_rng(seed)
    K, n, _ = source.identity_basis.shape
    B = source.blendshapes.shape[0]
    z = rng.normal(size=(identities, K))
    W = _expression_mixes(expressions, B, rng)
    k_mod = min(modulating_modes, K)
    A = rng.normal(size=(k_mod, B, B))
    a = identity_dependence
    scale = 1 + a * 0.25 * np.tanh(z[:, 0])
    mix = np.eye(B) + a * 0.15 * np.einsum("ik,kbc->ibc", np.tanh(z[:, :k_mod]), A) / np.sqrt(k_mod)
    M = scale[:, None, None, None] * np.broadcast_to(mix[:, None], (identities, expressions, B, B))
    M = M + performance_noise * 0.15 * rng.normal(size=(identities, expressions, B, B))
    weights = np.einsum("iebc,ec->ieb", M, W)
    spatial = _spatial_parameters(source, identities, W, seed) if spatial_variation > 0 else None
    out = np.empty((identities, expressions, n, 3), dtype=dtype)
    step = max(1, 2 ** 27 // (expressions * n * 3 * 8))
    for start in range(0, identities, step):
        block = slice(start, start + step)
        ids = source.mean + np.einsum("ik,kvc->ivc", z[block], source.identity_basis)
        displacement = np.einsum("ieb,bvc->ievc", weights[block], source.blendshapes)
        if spatial is not None:
            displacement = _apply_spatial(displacement, W, spatial, spatial_variation, block)
        out[block] = ids[:, None] + displacement
    return out


def _expression_mixes(expressions: int, B: int, rng: np.random.Generator) -> np.ndarray:
    """[d3, B] blendshape mixes: expression 0 neutral, then mostly one blendshape each (d3 - 1 <= B)
    or random non-negative mixtures."""
    W = np.zeros((expressions, B))
    for e in range(1, expressions):
        if expressions - 1 <= B:
            W[e, (e - 1) % B] = 1.0
            W[e] += 0.15 * np.abs(rng.normal(size=B))
        else:
            W[e] = rng.dirichlet(np.full(B, 0.5)) * rng.uniform(1.0, 2.0)
    return W


def make_database(source: Optional[FaceModelSource] = None, identities: int = 10, expressions: int = 5,
                  missing_rate: float = 0.0, permuted_rate: float = 0.0, seed: int = 0,
                  identity_dependence: float = 1.0, performance_noise: float = 0.0,
                  corrupt_rate: float = 0.0, drifted_rate: float = 0.0, drift_mm: float = 3.0,
                  spatial_variation: float = 0.0, bad_rate: float = 0.0) -> SyntheticDatabase:
    """A database with known truth: ``missing_rate`` of the slots hidden, ``corrupt_rate`` of them
    replaced by simulated scans (:func:`simulate_scan`; every identity and expression keeps a
    registered shape), ``permuted_rate`` of the identities with randomly permuted expression labels,
    ``drifted_rate`` of the registered shapes slid over their surface by up to ``drift_mm`` (:func:`simulate_drift`;
    ``drifted`` marks them), ``bad_rate`` of the others replaced by failed registrations of every kind in
    turn (:func:`simulate_bad_registration`; ``bad`` maps each to its kind). ``valid``: each corrupt
    slot's valid region. ``spatial_variation`` > 0: the harder variant (:func:`draw_tensor`)."""
    source = source or builtin_face_model()
    rng = np.random.default_rng(seed + 7919)
    truth = draw_tensor(source, identities, expressions, seed, identity_dependence, performance_noise,
                        spatial_variation=spatial_variation)
    perm = np.tile(np.arange(expressions), (identities, 1))
    n_perm = int(round(permuted_rate * identities))
    for i in rng.choice(identities, size=n_perm, replace=False):
        p = rng.permutation(expressions)
        while expressions > 1 and (p == np.arange(expressions)).all():
            p = rng.permutation(expressions)
        perm[i] = p
    labelled = np.take_along_axis(truth, perm[:, :, None, None], axis=1)
    n_missing = int(round(missing_rate * identities * expressions))
    n_corrupt = int(round(corrupt_rate * identities * expressions))
    unknown = removable_mask(np.ones((identities, expressions), bool), n_missing + n_corrupt, rng)
    flat = np.flatnonzero(unknown)
    corrupt = np.zeros_like(unknown)
    corrupt.flat[rng.permutation(flat)[:n_corrupt]] = True
    shapes = labelled.copy()
    shapes[unknown] = np.nan
    names = [[f"Id_{i + 1}_Exp{e + 1}.off" for e in range(expressions)] for i in range(identities)]
    scans, valid = {}, {}
    for i, e in zip(*np.nonzero(corrupt)):
        scan, mask = simulate_scan(labelled[i, e], source.faces, source.landmark_indices, rng,
                                   name=f"Id_{i + 1}_Exp{e + 1}_scan.off")
        scans[(int(i), int(e))], valid[(int(i), int(e))] = scan, torch.from_numpy(mask)
    drifted = np.zeros_like(unknown)
    n_drift = int(round(drifted_rate * int((~unknown).sum())))
    if n_drift:
        drifted.flat[rng.choice(np.flatnonzero(~unknown), size=n_drift, replace=False)] = True
        shapes[drifted] = simulate_drift(shapes[drifted], source.texcoords, source.faces, rng, drift_mm)
    bad = _bad_registrations(shapes, labelled, ~unknown & ~drifted, source.faces, rng, bad_rate)
    db = FaceDatabase(torch.from_numpy(shapes), torch.from_numpy(~unknown), torch.from_numpy(source.faces),
                      scans=scans, landmark_indices=torch.from_numpy(source.landmark_indices),
                      texcoords=torch.from_numpy(source.texcoords), names=names,
                      source=f"synthetic[{source.name}, {identities}x{expressions}, seed {seed}]", landmarks=source.ibug)
    return SyntheticDatabase(db, torch.from_numpy(labelled), torch.from_numpy(perm), source.name, valid,
                             torch.from_numpy(drifted), bad)


def make_joined_database(source: Optional[FaceModelSource] = None, full: Tuple[int, int] = (30, 12),
                         partial: Tuple[int, int] = (30, 5), missing_rate: float = 0.0, seed: int = 0,
                         **generator) -> SyntheticDatabase:
    """Two databases joined, as the paper's own model joined BU-3DFE (100 identities x 7
    expressions) with Bosphorus (105 x 23): ``full`` = (identities, expressions) of the group that
    shows every expression, then ``partial`` = (identities, expressions) of a group that shows only
    the first ``partial[1]`` of them. The slots (i >= full[0], e >= partial[1]) are missing as one
    block, and ``missing_rate`` of the other slots besides, at random (every identity and expression
    keeps a registered shape). ``generator``: :func:`make_database`'s face settings
    (``spatial_variation``, ``performance_noise``, ``identity_dependence``)."""
    (d2_full, d3), (d2_partial, d3_partial) = full, partial
    if not 0 < d3_partial < d3:
        raise ValueError(f"the partial group shows {d3_partial} of the {d3} expressions: it must show "
                         f"at least one and fewer than all")
    syn = make_database(source, d2_full + d2_partial, d3, seed=seed, **generator)
    registered = np.ones((d2_full + d2_partial, d3), bool)
    registered[d2_full:, d3_partial:] = False
    rng = np.random.default_rng(seed + 15485863)
    registered &= ~removable_mask(registered, int(round(missing_rate * registered.sum())), rng)
    db = syn.database.with_registered(torch.from_numpy(registered), source=(
        f"synthetic[{syn.source}, joined {d2_full}x{d3} + {d2_partial}x{d3_partial}, seed {seed}]"))
    return dataclasses.replace(syn, database=db)


#: the failed registrations :func:`simulate_bad_registration` makes: a region pushed along the normal,
#: a region collapsed onto a plane, another identity's shape in the slot, a rigid error, one side sheared
BAD_REGISTRATION_KINDS = ("regional", "collapsed", "other_identity", "rigid", "fold")


def simulate_bad_registration(shape: np.ndarray, faces: np.ndarray, rng: np.random.Generator, kind: str,
                              other: Optional[np.ndarray] = None) -> np.ndarray:
    """A failed registration [n, 3] of the true ``shape`` [n, 3] (mm), of one of
    :data:`BAD_REGISTRATION_KINDS`:

    - ``regional``: a disc of 20-30% of the face's diagonal around a random vertex pushed 5-10 mm
      along the normals (in or out), with a smooth (raised-cosine) rim;
    - ``collapsed``: such a disc flattened onto its least-squares plane;
    - ``other_identity``: ``other`` (another identity's shape, e.g. of the same expression);
    - ``rigid``: the shape rotated by 3-5 degrees about its centroid, or moved by 3-5 mm;
    - ``fold``: one side (left or right of the centroid) folded: sheared along the face's depth
      axis, by 5-10 mm at its edge.
    """
    shape = np.asarray(shape, dtype=np.float64)
    centre = shape.mean(0)
    if kind in ("regional", "collapsed"):
        diagonal = float(np.linalg.norm(shape.max(0) - shape.min(0)))
        seed_point = shape[rng.integers(len(shape))]
        d = np.linalg.norm(shape - seed_point, axis=1) / (rng.uniform(0.2, 0.3) * diagonal)
        w = 0.5 * (1 + np.cos(np.pi * np.minimum(d, 1.0)))  # 1 at the seed, 0 from the rim on
        if kind == "regional":
            push = rng.uniform(5.0, 10.0) * rng.choice([-1.0, 1.0])
            return shape + push * w[:, None] * vertex_normals(shape, faces)
        inside = w > 0
        mid = (w[inside, None] * shape[inside]).sum(0) / w[inside].sum()
        normal = np.linalg.svd(shape[inside] - mid, full_matrices=False)[2][-1]
        return shape - w[:, None] * ((shape - mid) @ normal)[:, None] * normal
    if kind == "other_identity":
        if other is None:
            raise ValueError("simulate_bad_registration: kind 'other_identity' needs the other shape")
        return np.array(other, dtype=np.float64)
    if kind == "rigid":
        if rng.random() < 0.5:
            return (shape - centre) @ _random_rotation(rng, rng.uniform(3.0, 5.0)).T + centre
        direction = rng.normal(size=3)
        return shape + rng.uniform(3.0, 5.0) * direction / np.linalg.norm(direction)
    if kind == "fold":
        side = rng.choice([-1.0, 1.0])
        lateral = np.maximum(side * (shape[:, 0] - centre[0]), 0.0)
        depth = int(np.argmin(np.ptp(shape, axis=0)))  # the face's thinnest axis
        out = shape.copy()
        out[:, depth] += rng.uniform(5.0, 10.0) * rng.choice([-1.0, 1.0]) * lateral / max(lateral.max(), 1e-12)
        return out
    raise ValueError(f"simulate_bad_registration: kind must be one of {', '.join(BAD_REGISTRATION_KINDS)}, got {kind!r}")


def registration_fault(bad: np.ndarray, truth: np.ndarray, mm: float = 3.0, share: float = 0.1) -> bool:
    """Whether ``bad`` [n, 3] is a fault of ``truth`` [n, 3] worth finding: at least ``share`` of
    its vertices at least ``mm`` from their true place."""
    return float((np.linalg.norm(np.asarray(bad) - np.asarray(truth), axis=1) >= mm).mean()) >= share


def _bad_registrations(shapes: np.ndarray, labelled: np.ndarray, candidates: np.ndarray, faces: np.ndarray,
                       rng: np.random.Generator, rate: float) -> Dict[Tuple[int, int], str]:
    """Replace round(rate x registered shapes) of the ``candidates`` (bool [d2, d3]) in ``shapes``
    (in place) by failed registrations, the kinds in turn; {slot: kind}."""
    count = int(round(rate * int(candidates.sum())))
    if count == 0:
        return {}
    d2 = shapes.shape[0]
    out = {}
    for k, flat in enumerate(rng.choice(np.flatnonzero(candidates), size=count, replace=False)):
        i, e = divmod(int(flat), shapes.shape[1])
        kind = BAD_REGISTRATION_KINDS[k % len(BAD_REGISTRATION_KINDS)]
        other = labelled[(i + 1 + int(rng.integers(d2 - 1))) % d2, e] if kind == "other_identity" and d2 > 1 else None
        if other is None and kind == "other_identity":
            kind = "regional"
        shapes[i, e] = simulate_bad_registration(labelled[i, e], faces, rng, kind, other)
        out[(i, e)] = kind
    return out


def drift_field(texcoords: np.ndarray, rng: np.random.Generator, amplitude: float, fixed: np.ndarray,
                bumps: int = 6, width: float = 0.15, falloff: float = 0.08) -> np.ndarray:
    """A smooth random 2D displacement field [n, 2] in texture units: ``bumps`` Gaussian bumps of
    random direction and width ``width``, scaled so the largest displacement is ``amplitude``, and
    faded to zero within ``falloff`` (texture units) of the ``fixed`` vertices (bool [n], e.g. the
    mesh boundary), so drifted vertices stay inside the surface."""
    p = texcoords
    lo, hi = p.min(0), p.max(0)
    field = np.zeros_like(p)
    for _ in range(bumps):
        c = lo + rng.random(2) * (hi - lo)
        angle = rng.random() * 2 * math.pi
        g = np.exp(-((p - c) ** 2).sum(1) / (2 * width ** 2))
        field += g[:, None] * np.array([math.cos(angle), math.sin(angle)]) * rng.uniform(0.5, 1.0)
    if fixed.any():
        dist = cKDTree(p[fixed]).query(p)[0]
        x = np.clip(dist / falloff, 0, 1)
        field *= (x * x * (3 - 2 * x))[:, None]
    peak = np.linalg.norm(field, axis=1).max()
    return field * (amplitude / peak if peak > 0 else 0.0)


def simulate_drift(shapes: np.ndarray, texcoords: np.ndarray, faces: np.ndarray, rng: np.random.Generator,
                   drift_mm: float = 3.0) -> np.ndarray:
    """Shapes [S, n, 3] whose vertices slid over their own surface: vertex k moves to
    Phi(p_k + delta_k), Phi the shape's thin-plate spline over the texture coordinates p and delta a
    smooth random field (:func:`drift_field`) scaled so the largest
    3D displacement is about ``drift_mm``, zero at the mesh boundaries. Same surface, wrong
    correspondence."""
    from .correspondence.spline import SplineBasis, mm_per_texture_unit

    p = torch.from_numpy(np.asarray(texcoords, dtype=np.float64))
    basis = SplineBasis(p)
    fixed = np.zeros(p.shape[0], bool)
    for loop in boundary_loops(faces, p.shape[0]):
        fixed[loop] = True
    out = np.empty_like(shapes)
    for k, shape in enumerate(shapes):
        y = torch.from_numpy(shape)
        unit = drift_mm / mm_per_texture_unit(y, p, torch.from_numpy(np.asarray(faces)))
        delta = torch.from_numpy(drift_field(p.numpy(), rng, unit, fixed))
        out[k] = basis.fit(y).evaluate(p + delta).numpy()
    return out


def _random_rotation(rng: np.random.Generator, degrees: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(degrees)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def simulate_scan(shape: np.ndarray, faces: np.ndarray, landmark_indices: np.ndarray, rng: np.random.Generator,
                  name: str = "scan", occluder: Optional[str] = None, density: float = 2.0,
                  noise: float = 0.3, outlier_rate: float = 0.01, rotation_deg: float = 3.0,
                  translation: float = 3.0, landmark_noise: float = 1.0, return_motion: bool = False,
                  landmark_set: Optional[LandmarkSet] = None, landmark_missing: float = 0.0):
    """A corrupt scan of ``shape`` [n, 3] (y up, z towards the viewer) and its valid region.

    The surface is resampled (area-weighted random points, ``density`` x n of them, so there is
    no vertex correspondence), an occluder (``hand``: a disc over the mouth/cheek, ``hair``: a band
    over the forehead, ``glasses``: a band over the eyes, ``none``; random among the first three if None) removes the face behind
    it and puts a sheet 10-20 mm in front of it, points get Gaussian noise (``noise`` mm) and
    ``outlier_rate`` of them spikes of 5-20 mm, and the whole scan is moved by a small rigid
    motion. Landmarks: the template landmarks (``landmark_set``'s points, if given, else the
    ``landmark_indices`` vertices), moved, with Gaussian noise of ``landmark_noise`` mm per
    coordinate, NaN where occluded and for a random ``landmark_missing`` share of them (a detector
    that found no point there). Returns (Scan, valid [n] bool: template vertices not occluded and within
    max(2 mm, median template edge) of clean scan data, where the scan can be trusted); with
    ``return_motion`` also the rigid motion applied, shape frame -> scan frame, as a
    :class:`rmm_torch.geometry.Similarity` (what a scan fit's pose should find).
    """
    v = np.asarray(shape, np.float64)
    f = np.asarray(faces, np.int64)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    m = max(int(density * len(v)), 16)
    pick = rng.choice(len(f), size=m, p=area / area.sum())
    r1, r2 = rng.random(m), rng.random(m)
    s1 = np.sqrt(r1)
    pts = (1 - s1)[:, None] * tri[pick, 0] + (s1 * (1 - r2))[:, None] * tri[pick, 1] + (s1 * r2)[:, None] * tri[pick, 2]
    lmk = v[landmark_indices]
    lo, hi = v.min(0), v.max(0)
    kind = occluder or rng.choice(["hand", "hair", "glasses"])
    eyes_y = lmk[:4, 1].mean()
    if kind == "hand":
        centre = lmk[rng.choice([8, 9, 10])] + rng.normal(scale=5.0, size=3)
        radius = rng.uniform(22.0, 32.0)
        inside = lambda p: np.linalg.norm((p - centre)[:, :2], axis=1) < radius  # noqa: E731
    elif kind == "hair":
        top = hi[1] - rng.uniform(0.15, 0.25) * (hi[1] - lo[1])
        inside = lambda p: p[:, 1] > top  # noqa: E731
    elif kind == "none":
        inside = lambda p: np.zeros(len(p), dtype=bool)  # noqa: E731
    elif kind == "glasses":
        half = rng.uniform(8.0, 12.0)
        inside = lambda p: np.abs(p[:, 1] - eyes_y) < half  # noqa: E731
    else:
        raise ValueError(f"unknown occluder '{kind}'")
    hidden_pts = inside(pts)
    face_pts = pts[~hidden_pts] + rng.normal(scale=noise, size=(int((~hidden_pts).sum()), 3))
    clean = face_pts.copy()
    sheet = pts[hidden_pts].copy()
    if len(sheet):  # the occluder: a flat sheet in front of the hidden part of the face
        sheet[:, 2] = sheet[:, 2].max() + rng.uniform(10.0, 20.0)
    sheet += rng.normal(scale=noise, size=sheet.shape)
    out = np.concatenate([face_pts, sheet])
    spikes = rng.random(len(out)) < outlier_rate
    out[spikes] += rng.choice([-1.0, 1.0], size=(int(spikes.sum()), 1)) * rng.uniform(5, 20, size=(int(spikes.sum()), 1)) \
        * np.array([0.0, 0.0, 1.0])
    R = _random_rotation(rng, rotation_deg)
    t = rng.normal(scale=translation / np.sqrt(3), size=3)
    centre_v = v.mean(0)
    move = lambda p: (p - centre_v) @ R.T + centre_v + t  # noqa: E731
    points = lmk if landmark_set is None else landmark_set.positions(torch.from_numpy(v)).numpy()
    landmarks = _detected(points, move, inside, rng, landmark_noise, landmark_missing)
    d, _ = cKDTree(clean).query(v) if len(clean) else (np.full(len(v), np.inf), None)
    edges = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)
    valid = (~inside(v)) & (d < max(2.0, float(np.median(edges))))
    scan = Scan(torch.from_numpy(move(out)), None, torch.from_numpy(landmarks), name)
    if return_motion:
        motion = Similarity(1.0, torch.from_numpy(R), torch.from_numpy(centre_v - R @ centre_v + t))
        return scan, valid, motion
    return scan, valid


def _detected(points: np.ndarray, move, inside, rng: np.random.Generator, noise: float, missing: float) -> np.ndarray:
    """[L, 3] landmarks a detector reports for the true ``points``: moved with the scan, Gaussian
    noise per coordinate, NaN where occluded and for a random ``missing`` share."""
    landmarks = move(points) + rng.normal(scale=noise, size=points.shape)
    landmarks[inside(points)] = np.nan
    if missing > 0:
        landmarks[rng.random(len(landmarks)) < missing] = np.nan
    return landmarks


def with_simulated_scan(db: FaceDatabase, i: int, e: int, rng: np.random.Generator,
                        **scan_options) -> Tuple[FaceDatabase, np.ndarray]:
    """Self-validation of corrupt-scan reconstruction on real data: the database with registered
    slot (i, e) turned into a corrupt slot whose scan is simulated from its own shape
    (:func:`simulate_scan`, ``scan_options`` passed on). Returns (database, valid [n] bool); the
    removed shape is ``db.shapes[i, e]``. Needs the template landmark indices."""
    if not bool(db.registered[i, e]):
        raise ValueError(f"{db.slot_name(i, e)} is not registered")
    if db.landmark_indices is None:
        raise ValueError(f"{db.source}: simulating a scan needs template landmark indices")
    scan, valid = simulate_scan(db.shapes[i, e].numpy(), db.faces.numpy(), db.landmark_indices.numpy(), rng,
                                name=f"{db.slot_name(i, e)} (simulated scan)", **scan_options)
    registered = db.registered.clone()
    registered[i, e] = False
    hidden = db.with_registered(registered)
    return dataclasses.replace(hidden, scans={**hidden.scans, (i, e): scan}), valid


assert len(_IBUG_CANONICAL) == len(LANDMARK_NAMES)
