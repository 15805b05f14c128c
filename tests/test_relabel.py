import numpy as np
import pytest
import torch

from rmm_torch import FaceDatabase, RMMConfig, RMMTrainer
from rmm_torch.energies import compactness
from rmm_torch.relabel import (ConsistentIdentityEnergy, IdentityEnergy, RelabelSettings, group_moves,
                               labelled_compactness, relabel_pass, virtual_shapes)
from rmm_torch.streaming import tensor_gram as centred_gram
from rmm_torch.metrics import restored_fraction
from rmm_torch.database import Scan
from rmm_torch.synthetic import make_database

from conftest import SFM, needs_sfm


def low_rank_tensor(d2=12, d3=5, d1=60, seed=0):
    """Multilinear rank (3, d3) plus a mean: low identity rank, every expression distinct."""
    g = torch.Generator().manual_seed(seed)
    U2, U3 = torch.randn(d2, 3, generator=g), torch.randn(d3, d3, generator=g)
    core = torch.randn(3, d3, d1, generator=g) * 10
    return 50 * torch.randn(d1, generator=g) + torch.einsum("pqd,ip,eq->ied", core, U2, U3)


def permuted(X, perm):
    """Tensor whose position (i, e) holds X[i, perm[i, e]]."""
    return torch.gather(X, 1, perm[:, :, None].expand_as(X))


def test_candidate_energy_equals_full_recompute():
    X = low_rank_tensor()
    d2, d3, _ = X.shape
    G = centred_gram(X)
    rng = np.random.default_rng(0)
    perm = np.stack([rng.permutation(d3) for _ in range(d2)])
    assert abs(labelled_compactness(G, torch.from_numpy(perm), d2, d3)
               - float(compactness(permuted(X, torch.from_numpy(perm))))) < 1e-10
    for i in (0, 5, 11):
        f = IdentityEnergy(G.numpy().reshape(d2, d3, d2, d3), perm, i)
        for _ in range(5):
            sigma = rng.permutation(d3)
            p2 = perm.copy()
            p2[i] = sigma
            full = float(compactness(permuted(X, torch.from_numpy(p2))))
            assert abs(f(sigma) - full) <= 1e-10 * abs(full)


def test_missing_inputs_stand_for_their_positions_virtual_shape():
    """With identity i's missing inputs replaced by the additive prediction of the position they are
    placed at, the energy equals a full recompute of that tensor (centred by the current mean)."""
    X = low_rank_tensor(seed=1)
    d2, d3, d1 = X.shape
    registered = torch.ones(d2, d3, dtype=torch.bool)
    registered[2, 1] = registered[2, 3] = registered[7, 0] = False
    G = centred_gram(X)
    perm = np.tile(np.arange(d3), (d2, 1))
    VG, VV = virtual_shapes(G.numpy(), perm, registered.numpy(), 2)
    f = IdentityEnergy(G.numpy().reshape(d2, d3, d2, d3), perm, 2, missing=~registered[2].numpy(), virtual=(VG, VV))
    # explicit virtual shapes: least-squares additive prediction from the registered slots
    ii, ee = torch.meshgrid(torch.arange(d2), torch.arange(d3), indexing="ij")
    design = torch.zeros(d2 * d3, 1 + d2 + d3)
    design[:, 0] = 1
    design[torch.arange(d2 * d3), 1 + ii.reshape(-1)] = 1
    design[torch.arange(d2 * d3), 1 + d2 + ee.reshape(-1)] = 1
    obs = registered.reshape(-1)
    coef = torch.linalg.pinv(design[obs]) @ X.reshape(-1, d1)[obs]
    virtual = (design @ coef).reshape(d2, d3, d1)[2]
    mean = X.mean((0, 1))
    rng = np.random.default_rng(1)
    for _ in range(4):
        sigma = rng.permutation(d3)
        Z = X.clone()
        Z[2] = torch.stack([virtual[e] if not registered[2, sigma[e]] else X[2, sigma[e]] for e in range(d3)])
        C = Z - mean
        D2 = torch.einsum("aed,bed->ab", C, C) / d3 + 0.01 * torch.eye(d2)
        D3 = torch.einsum("aed,afd->ef", C, C) / d2 + 0.01 * torch.eye(d3)
        full = float(torch.logdet(D2) / d2 + torch.logdet(D3) / d3)
        assert abs(f(sigma) - full) <= 1e-9 * abs(full)


def _compactness(shapes, delta=0.01):
    """E_C of already centred shapes [d2, d3, d1] (no re-centring)."""
    d2, d3, _ = shapes.shape
    D2 = np.einsum("aek,bek->ab", shapes, shapes) / d3 + delta * np.eye(d2)
    D3 = np.einsum("aek,afk->ef", shapes, shapes) / d2 + delta * np.eye(d3)
    return np.linalg.slogdet(D2)[1] / d2 + np.linalg.slogdet(D3)[1] / d3


@pytest.mark.parametrize("rank", [(0, 0), (2, 3), (3, 5)])
def test_consistent_stand_ins_equal_an_explicit_refit_per_candidate(rank):
    """Each candidate's stand-ins are the least-squares fit alpha + t_e + sum_s u_s Y_se to identity
    i's registered inputs in that candidate's positions, computed here on coordinates."""
    rng = np.random.default_rng(0)
    d2, d3, d1 = 7, 6, 40
    X = rng.normal(size=(d2, d3, d1)) + rng.normal(size=(d2, 1, d1)) + rng.normal(size=(1, d3, d1))
    C = X - X.mean((0, 1))
    G = C.reshape(d2 * d3, d1) @ C.reshape(d2 * d3, d1).T
    perm = np.array([rng.permutation(d3) for _ in range(d2)])
    i = 2
    missing = np.zeros(d3, bool)
    missing[[1, 4]] = True
    f = ConsistentIdentityEnergy(G, perm, i, 0.01, missing, rank)
    others = [a for a in range(d2) if a != i]
    for _ in range(3):
        sigma = rng.permutation(d3)
        L = np.stack([C[a, sigma if a == i else perm[a]] for a in range(d2)])
        t = L[others].mean(0)
        R = L[others] - L[others].mean(1, keepdims=True)
        R = R - R.mean(0, keepdims=True)
        features = np.zeros((0, d3, d1))
        if rank[0]:
            P2 = np.linalg.eigh(np.einsum("aek,bek->ab", R, R))[1][:, ::-1][:, :rank[0]]
            P3 = np.linalg.eigh(np.einsum("aek,afk->ef", R, R))[1][:, ::-1][:, :rank[1]]
            features = np.einsum("as,ef,afk->sek", P2, P3 @ P3.T, R)
        O = np.flatnonzero(~missing[sigma])
        target = L[i, O] - t[O]
        F = features[:, O].transpose(1, 2, 0)  # [|O|, d1, r2]
        u = np.linalg.lstsq((F - F.mean(0)).reshape(-1, F.shape[2]), (target - target.mean(0)).reshape(-1),
                            rcond=None)[0] if rank[0] else np.zeros(0)
        alpha = (target - F @ u).mean(0)
        residual = ((target - F @ u - alpha) ** 2).sum()
        assert abs(f.residual(sigma) - residual) <= 1e-9 * residual
        for e in np.flatnonzero(missing[sigma]):
            L[i, e] = alpha + t[e] + np.einsum("s,sk->k", u, features[:, e])
        assert abs(f(sigma) - _compactness(L)) <= 1e-10 * abs(_compactness(L))


def planted(permuted_ids=(1, 4, 6, 9, 13)):
    """(X [16, 6, d1] in true labels, true permutation, centred Gram of the permuted data): input
    slot (i, u) of the data holds true expression true[i, u]."""
    X = low_rank_tensor(d2=16, d3=6, seed=2)
    d2, d3, _ = X.shape
    g = torch.Generator().manual_seed(3)
    true = torch.arange(d3).repeat(d2, 1)
    for i in permuted_ids:
        true[i] = torch.randperm(d3, generator=g)
    return X, true, centred_gram(permuted(X, true))


def test_planted_permutations_are_restored_and_correct_labels_kept():
    X, true, G = planted()
    d2, d3, _ = X.shape
    perm = torch.arange(d3).repeat(d2, 1)
    changed = set()
    for seed in range(5):  # passes until one changes nothing, as the trainer does
        report = relabel_pass(G, perm, d2, d3, seed=seed)
        changed |= set(report.changed)
        perm = report.permutation
        if not report.changed:
            break
    assert not report.changed and changed == {1, 4, 6, 9, 13}
    assert restored_fraction(perm, true) == 1.0
    perm = torch.arange(d3).repeat(d2, 1)
    clean = relabel_pass(centred_gram(X), perm, d2, d3, seed=0)
    assert clean.changed == [] and torch.equal(clean.permutation, perm)


def test_group_move_reunites_a_group_with_two_expressions_exchanged():
    """A third of the identities agree on labels with expressions 1 and 3 exchanged: the group
    move exchanges them in the whole group (and no one else); E_C drops."""
    X = low_rank_tensor(d2=12, d3=5, seed=4)
    d2, d3, _ = X.shape
    G4 = centred_gram(X).numpy().reshape(d2, d3, d2, d3)
    perm = np.tile(np.arange(d3), (d2, 1))
    group = [2, 5, 7, 10]
    perm[np.ix_(group, [1, 3])] = perm[np.ix_(group, [3, 1])]
    found, moves, _ = group_moves(G4, perm, np.ones((d2, d3), bool), 0.01, 0.0)
    assert moves and moves[0][:2] == (1, 3) and moves[0][2] == group
    assert restored_fraction(torch.from_numpy(found), torch.arange(d3).repeat(d2, 1)) == 1.0
    assert labelled_compactness(torch.from_numpy(G4.reshape(d2 * d3, -1)), torch.from_numpy(found), d2, d3) < \
        labelled_compactness(torch.from_numpy(G4.reshape(d2 * d3, -1)), torch.from_numpy(perm), d2, d3)
    # a consistent labelling has no group move to make
    assert group_moves(G4, np.tile(np.arange(d3), (d2, 1)), np.ones((d2, d3), bool), 0.01, 0.0)[1] == []


def test_trainer_relabels_builtin_faces_with_missing_shapes_and_is_deterministic():
    syn = make_database(None, 30, 6, missing_rate=0.1, permuted_rate=0.5, seed=4, performance_noise=0.25)
    cfg = RMMConfig(relabel=True, seed=2, runtime={"threads": 1})  # bit-identical at one thread count
    r1 = RMMTrainer(cfg).fit(syn.database)
    r2 = RMMTrainer(cfg).fit(syn.database)
    assert torch.equal(r1.permutation, r2.permutation) and torch.equal(r1.shapes, r2.shapes)
    assert restored_fraction(r1.permutation, syn.true_permutation, syn.database.registered) >= 0.9
    # shapes are in the corrected order; registered ones unchanged, only moved
    back = r1.in_input_order()
    reg = syn.database.registered
    assert torch.equal(back[reg], syn.database.shapes[reg])
    assert r1.relabelling and r1.relabelling[0].changed


@pytest.mark.parametrize("seed", [5, 7, 8])
def test_correctly_labelled_database_comes_back_unchanged(seed):
    """Seeds 7 and 8 are databases where E_C with stand-ins alone would move a missing input."""
    syn = make_database(None, 12, 5, missing_rate=0.1, seed=seed, performance_noise=0.25)
    r = RMMTrainer(RMMConfig(relabel=True)).fit(syn.database)
    assert torch.equal(r.permutation, torch.arange(5).repeat(12, 1))
    assert all(not rep.changed for rep in r.relabelling)


def test_too_few_identities_are_not_relabelled(caplog):
    syn = make_database(None, 4, 3, permuted_rate=0.5, seed=0)
    r = RMMTrainer(RMMConfig(relabel=True)).fit(syn.database)
    assert torch.equal(r.permutation, torch.arange(3).repeat(4, 1))
    assert r.relabelling[0].skipped and "too few" in caplog.text


def test_relabelled_database_moves_names_masks_and_scans():
    syn = make_database(None, 5, 4, missing_rate=0.2, seed=1)
    db = syn.database
    scan = Scan(torch.randn(40, 3) * 30, torch.tensor([[0, 1, 2]]), name="s.off")
    i, u = [tuple(s) for s in (~db.registered).nonzero().tolist()][0]
    db = FaceDatabase(db.shapes, db.registered, db.faces, {(i, u): scan}, names=db.names)
    perm = torch.arange(4).repeat(5, 1)
    perm[i] = torch.tensor([3, 2, 1, 0])
    rel = db.relabelled(perm)
    assert rel.names[i][0] == db.names[i][3] and rel.registered[i, 3 - u] == db.registered[i, u]
    assert (i, 3 - u) in rel.scans
    reg = db.registered[i, 3]
    if reg:
        assert torch.equal(rel.shapes[i, 0], db.shapes[i, 3])
    with pytest.raises(Exception, match="permutation"):
        db.relabelled(torch.zeros(5, 4, dtype=torch.long))


def test_additive_stand_ins_leave_a_correct_database_unchanged(monkeypatch):
    import rmm_torch.relabel.passes as passes

    monkeypatch.setattr(passes, "STAND_INS", "additive")  # the stand-ins and margin before the consistent ones
    monkeypatch.setattr(passes, "MISSING_MARGIN_FACTOR", 0.5)
    syn = make_database(None, 12, 5, missing_rate=0.1, seed=5, performance_noise=0.25)
    r = RMMTrainer(RMMConfig(relabel=True)).fit(syn.database)
    assert torch.equal(r.permutation, torch.arange(5).repeat(12, 1))


def test_bad_relabel_settings():
    for bad, match in ((dict(margin_factor=-1), "relabelling.margin_factor must be >= 0"),
                       (dict(levels=0), "relabelling.levels must be >= 1"),
                       (dict(candidates=0), "relabelling.candidates must be >= 1"),
                       (dict(misfit_drop=1.0), "misfit_drop")):
        with pytest.raises(ValueError, match=match):
            RMMConfig(relabelling=bad).validate()
        with pytest.raises(ValueError, match=match):
            relabel_pass(torch.eye(4), torch.arange(2).repeat(2, 1), 2, 2, 0, RelabelSettings(**bad))


def test_reported_gain_is_the_whole_passs_measured_gain():
    """Every change a pass reports carries the E_C gain it measured: E_C with the identity at its
    input labels minus E_C at its new ones, every other identity at its final labels (it was 0.0 for
    identities moved by the sweeps before threshold accepting, which found nothing more)."""
    X, _, G = planted()
    d2, d3, _ = X.shape
    start = torch.arange(d3).repeat(d2, 1)
    report = relabel_pass(G, start, d2, d3, seed=0)
    from rmm_torch.relabel.passes import RELATIVE_DELTA

    delta = 0.01 + RELATIVE_DELTA * float(torch.trace(G)) / (d2 * d3)
    final = report.permutation
    accepted = [c for c in report.changes if c.accepted]
    assert accepted and {c.identity for c in accepted} == set(report.changed)
    for c in accepted:
        back = final.clone()
        back[c.identity] = start[c.identity]
        expected = labelled_compactness(G, back, d2, d3, delta) - labelled_compactness(G, final, d2, d3, delta)
        assert c.gain == pytest.approx(expected, rel=1e-6, abs=1e-9) and c.gain > 0
        assert c.after == final[c.identity].tolist()


@pytest.mark.parametrize("seed,spatial", [(1, 0.0), (2, 0.0), (1, 1.0)])
def test_small_databases_keep_their_correct_identities(seed, spatial):
    """Built-in 12 x 6, 25% permuted (the harder variant too): E_C alone (misfit rule off) moved 4, 2
    and 6 of the 9 correctly labelled identities and restored 2, 2 and 1 of the 3 permuted; with the
    rule none moves, at least as many are restored (3, 3, 2), and E_C's preferences that it
    overrules are reported as left alone, with their misfit drops."""
    from rmm_torch.metrics import relabelling_outcome

    syn = make_database(None, 12, 6, permuted_rate=0.25, seed=seed, performance_noise=0.25, spatial_variation=spatial)
    db = syn.database
    outcomes, left = {}, {}
    for drop in (0.0, 0.3):
        cfg = RMMConfig(relabel=True, seed=seed, outer_iterations=0, runtime={"threads": 1},
                        relabelling={"misfit_drop": drop})
        result = RMMTrainer(cfg).fit(db)
        outcomes[drop] = relabelling_outcome(result.permutation, syn.true_permutation)
        left[drop] = [entry for rep in result.relabelling for entry in rep.left_alone]
    assert outcomes[0.0]["correct_changed"] >= 2 and left[0.0] == []
    assert outcomes[0.3]["correct_changed"] == 0
    assert outcomes[0.3]["restored"] > outcomes[0.0]["restored"]
    assert left[0.3] and all(not d >= 0.3 for _, d in left[0.3])


def test_expression_misfit_is_the_distance_to_the_others_median():
    """The misfit rule's measure on a tensor with known answers: identity 0's two expressions
    exchanged misfit by exactly twice the squared distance of the two median offsets."""
    from rmm_torch.relabel.misfit import ExpressionMisfit

    offsets = np.zeros((5, 2, 3))
    offsets[:, 0, 0], offsets[:, 1, 0] = -1.0, 1.0  # every identity: expression 0 at -1, 1 at +1
    offsets[3, 0, 0] = 7.0  # one outlier the median ignores
    judged = np.ones((5, 2), bool)
    labels = np.tile(np.arange(2), (5, 1))
    f = ExpressionMisfit(offsets, judged, labels, 0, weighted=False)
    assert f(np.array([0, 1])) == 0.0 and f(np.array([1, 0])) == pytest.approx(4.0)
    assert f.drop(np.array([1, 0]), np.array([0, 1])) == pytest.approx(1.0)
    assert np.array_equal(f.best(), [0, 1])
    judged[0, 1] = False  # identity 0's second input has no data: only the first is measured
    assert ExpressionMisfit(offsets, judged, labels, 0, weighted=False)(np.array([1, 0])) == pytest.approx(4.0)
    # weighted: each coordinate by 1 / (the others' MAD^2 pooled over positions + 0.1% of its mean)
    offsets[3, 0, 0] = -1.0
    offsets[1:, :, 1] = np.array([0.0, 2.0, -2.0, 4.0])[:, None]  # median 1, MAD 2 in coordinate 1
    judged[:] = True
    w = ExpressionMisfit(offsets, judged, labels, 0).weight
    floor = 1e-3 * 4.0 / 3  # the mean pooled spread is (0 + 4 + 0) / 3
    assert w == pytest.approx([1 / floor, 1 / (4.0 + floor), 1 / floor])


def test_relabelling_outcome_counts_restored_and_wrongly_changed_identities():
    from rmm_torch.metrics import relabelling_outcome

    true = torch.tensor([[0, 1, 2], [1, 0, 2], [2, 0, 1], [0, 1, 2]])  # identities 1 and 2 permuted
    found = torch.tensor([[0, 1, 2], [1, 0, 2], [0, 1, 2], [1, 0, 2]])  # 1 restored, 2 not, 3 broken
    assert relabelling_outcome(found, true) == {"permuted": 2, "restored": 1, "correct": 2, "correct_changed": 1}
    # missing inputs are not judged: identity 3's exchange of two missing inputs changes nothing judged
    registered = torch.ones(4, 3, dtype=torch.bool)
    registered[3, :2] = False
    assert relabelling_outcome(found, true, registered)["correct_changed"] == 0
    registered[3, 1] = True  # a registered input moved to another position: a wrong change
    assert relabelling_outcome(found, true, registered)["correct_changed"] == 1


@pytest.mark.slow
def test_flagship_demo_restores_the_permuted_and_keeps_the_correct():
    """``rmm-train experiment=full``'s database (built-in 12 x 6, 10% missing, 5% corrupt, 25%
    permuted): one permuted identity has a corrupt slot, one correct identity two. Judged by their
    scans, the corrupt slots neither block the restoration nor move; every change left has a gain."""
    from rmm_torch.data import DataSettings, load_data
    from rmm_torch.metrics import relabelling_outcome

    data = load_data(DataSettings(missing_rate=0.1, corrupt_rate=0.05, permuted_rate=0.25))
    db = data.database
    result = RMMTrainer(RMMConfig(relabel=True, runtime={"threads": 1})).fit(db)  # one thread: reproducible
    outcome = relabelling_outcome(result.permutation, data.true_permutation, ~db.missing)
    assert outcome == {"permuted": 3, "restored": 3, "correct": 9, "correct_changed": 0}
    assert all(c.gain > rep.margin for rep in result.relabelling for c in rep.changes if c.accepted)


def test_relabel_stage_works_on_the_data_tensor_in_place_and_leaves_it_as_it_was():
    """The stage permutes the data tensor in place (no copy of the data's size) and writes the corrupt
    slots' fits in during a pass: with no change, the state's data tensor comes back the same tensor
    with the same values (stand-ins, not fits, at the corrupt slots); with a change it becomes the
    new labelling's estimate, and the input database is untouched."""
    from rmm_torch.completion.settings import EstimateSettings
    from rmm_torch.completion.stage import EstimateStage
    from rmm_torch.logger import RunLogger
    from rmm_torch.pipeline import FitState
    from rmm_torch.relabel.stage import relabel

    def estimated(db):
        return EstimateStage("additive", EstimateSettings(), 0).run(FitState.start(db))

    syn = make_database(None, 10, 5, corrupt_rate=0.06, seed=3)
    db = syn.database
    state = estimated(db)
    tensor, before = state.data.values, state.data.values.clone()
    state.evidence = {tuple(s): syn.truth[tuple(s)] for s in db.corrupt.nonzero().tolist()}
    passes = relabel(state, RelabelSettings(), 3, 0, RunLogger())
    assert not any(rep.changed for rep in passes) and state.data.values is tensor and not state.labels_changed
    assert torch.equal(tensor, before)
    inputs_before = db.shapes.clone()
    mixed = make_database(None, 10, 5, permuted_rate=0.3, seed=3)
    state = estimated(mixed.database)
    passes = relabel(state, RelabelSettings(), 3, 0, RunLogger())
    assert any(rep.changed for rep in passes) and state.labels_changed and state.database is not mixed.database
    assert torch.equal(state.shapes, state.estimate.again(state.database))
    assert torch.equal(state.data.registered, state.database.registered)
    assert restored_fraction(state.permutation, mixed.true_permutation) == 1.0
    assert torch.equal(db.shapes.nan_to_num(), inputs_before.nan_to_num())


def test_shrunk_misfit_is_a_mahalanobis_distance_under_the_others_residual_covariance():
    """shrinkage a < 1: c x' (a c I + (1 - a) S)^-1 x in weighted coordinates, S the covariance of
    the *other* identities' residuals about their own medians (their farthest quarter trimmed), c
    its mean variance; a = 1 is the weighted distance itself."""
    from rmm_torch.relabel.misfit import MisfitTable

    rng = np.random.default_rng(0)
    d2, d3, k = 9, 3, 6
    offsets = rng.normal(size=(d2, d3, k)) * np.array([1.0, 2.0, 0.5, 1.0, 3.0, 1.0])
    judged = np.ones((d2, d3), bool)
    judged[4, 2] = False
    labels = np.tile(np.arange(d3), (d2, 1))
    a = 0.3
    table = MisfitTable(offsets, judged, labels, shrinkage=a)
    w = table.weight
    for i in (0, 4):
        # the others' residuals about their own medians (identity i left out), weighted
        med = np.stack([np.median(offsets[[j for j in range(d2) if j != i and judged[j, e]], e], axis=0)
                        for e in range(d3)])
        assert np.allclose(med, table.median_without(i))
        R = np.stack([(offsets[j, e] - med[e]) * np.sqrt(w) for j in range(d2) for e in range(d3)
                      if j != i and judged[j, e]])
        norms = (R ** 2).sum(1)
        R = R[norms <= np.quantile(norms, 0.75)]  # the farthest quarter trimmed
        assert np.allclose(np.sort((table.residuals_without(i) ** 2).sum(1)), np.sort((R ** 2).sum(1)))
        S = R.T @ R / len(R)
        c = np.trace(S) / k
        C = a * c * np.eye(k) + (1 - a) * S
        diff = rng.normal(size=(4, k))
        x = diff * np.sqrt(w)
        expected = c * np.einsum("bk,kl,bl->b", x, np.linalg.inv(C), x)
        assert table.misfit(i).distance(diff) == pytest.approx(expected, rel=1e-9)
        plain = table.misfit(i, shrinkage=1.0)
        assert plain.distance(diff) == pytest.approx(((diff ** 2) * w).sum(1), rel=1e-12)


def shared_direction_offsets(spread, seed=0, d2=12, d3=5, k=200, permuted_ids=(2, 7)):
    """Expression offsets: class means m_e (unit variance per coordinate) plus, per shape, a
    variation of size ``spread`` along 4 directions shared by every identity (each person's own
    way of performing the expression), plus 0.1 noise; identities ``permuted_ids`` with their
    inputs rotated one place. Returns (offsets [d2, d3, k] by input, true labelling [d2, d3])."""
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(d3, k))
    B = rng.normal(size=(4, k))
    X = means[None] + spread * np.einsum("iej,jk->iek", rng.normal(size=(d2, d3, 4)), B)
    X = X + 0.1 * rng.normal(size=X.shape)
    truth = np.tile(np.arange(d3), (d2, 1))
    for i in permuted_ids:
        truth[i] = np.roll(truth[i], 1)  # position e holds input truth[i, e]
    offsets = np.empty_like(X)
    for i in range(d2):
        offsets[i, truth[i]] = X[i]
    return offsets, truth


def test_misfit_shrinkage_is_chosen_where_identities_vary_along_shared_directions():
    """With large per-identity variation along shared directions the per-coordinate misfit sends
    identities to wrong labellings; the shrinkage the labels agree with best (below 1) gives every
    identity, the two permuted ones included, its true labelling. With isotropic variation the
    choice stays at 1 (the weighted distance)."""
    from rmm_torch.relabel.misfit import MisfitTable, choose_shrinkage

    candidates = [1.0, 0.5, 0.2, 0.1]
    offsets, truth = shared_direction_offsets(spread=3.0)
    d2, d3, _ = offsets.shape
    judged = np.ones((d2, d3), bool)
    start = np.tile(np.arange(d3), (d2, 1))
    alpha, agree = choose_shrinkage(offsets, judged, start, candidates)
    assert alpha < 1.0 and agree[alpha] > agree[1.0]

    def best(shrinkage):
        table = MisfitTable(offsets, judged, start, shrinkage=shrinkage)
        return np.stack([table.misfit(i).best(keep=start[i]) for i in range(d2)])

    assert (best(1.0) != truth).any(1).sum() >= 3
    assert np.array_equal(best(alpha), truth)
    plain, truth = shared_direction_offsets(spread=0.0)
    alpha, agree = choose_shrinkage(plain, judged, start, candidates)
    assert alpha == 1.0 and agree[1.0] == d2 - 2


@pytest.mark.parametrize("seed", [1, 3])
def test_shrunk_misfit_restores_identities_that_perform_expressions_their_own_way(seed, monkeypatch):
    """Built-in 12 x 6, harder variant (expressions differing per identity in space), 25% permuted:
    with the per-coordinate misfit alone (shrinkage [1.0], the rule before) 2 and 0 of the 3 permuted
    identities were restored; with the chosen shrinkage (below 1 here) all 3, and still no correct
    identity changes."""
    import rmm_torch.relabel.passes as passes
    from rmm_torch.metrics import relabelling_outcome

    syn = make_database(None, 12, 6, permuted_rate=0.25, seed=seed, performance_noise=0.25, spatial_variation=1.0)
    outcome = {}
    for name, shrinkage in (("before", (1.0,)), ("default", passes.MISFIT_SHRINKAGE)):
        monkeypatch.setattr(passes, "MISFIT_SHRINKAGE", shrinkage)
        cfg = RMMConfig(relabel=True, seed=seed, outer_iterations=0, runtime={"threads": 1})
        result = RMMTrainer(cfg).fit(syn.database)
        outcome[name] = relabelling_outcome(result.permutation, syn.true_permutation)
        if name == "default":
            assert all(rep.misfit_shrinkage < 1 for rep in result.relabelling if not rep.skipped)
    assert outcome["before"]["restored"] <= 2
    assert outcome["default"]["restored"] == 3 and outcome["default"]["correct_changed"] == 0


def test_misfit_drop_is_measured_on_the_inputs_a_change_moves():
    """Identity 0: input 0 in place but 3 away from the others' median (its own way of performing
    it), inputs 1 and 2 exchanged. Restoring them removes all of *their* misfit (drop 1); over every
    input it would read 2 x 4 / (9 + 2 x 4), and one misplaced input next to several idiosyncratic
    ones could never clear the rule."""
    from rmm_torch.relabel.misfit import ExpressionMisfit

    offsets = np.zeros((6, 3, 1))
    offsets[:, :, 0] = [-2.0, 0.0, 2.0]
    offsets[0, 0, 0] = -5.0
    judged = np.ones((6, 3), bool)
    labels = np.tile(np.arange(3), (6, 1))
    f = ExpressionMisfit(offsets, judged, labels, 0, weighted=False)
    wrong, right = np.array([0, 2, 1]), np.array([0, 1, 2])
    assert f(wrong) == pytest.approx((9 + 4 + 4) / 3) and f(right) == pytest.approx(3.0)
    assert f(wrong, wrong != right) == pytest.approx(4.0)
    assert f.drop(wrong, right) == pytest.approx(1.0)
    assert np.isnan(f.drop(right, wrong))  # the moved inputs had no misfit to lose


def test_misfit_drop_is_not_hidden_by_one_input_the_others_cannot_predict():
    """Identity 0: inputs 1, 2, 3 in a cycle, and input 3 also 26 away from its own median (a drifted
    registration). Restoring the cycle removes all of inputs 1 and 2's misfit and a quarter of input
    3's: the median drop over the moved inputs is 1, where one pooled ratio read 0.26, below the
    rule's default 0.3."""
    from rmm_torch.relabel.misfit import ExpressionMisfit

    offsets = np.zeros((6, 4, 1))
    offsets[:, :, 0] = [-2.0, 0.0, 2.0, 4.0]
    offsets[0, 3, 0] = 30.0
    judged = np.ones((6, 4), bool)
    labels = np.tile(np.arange(4), (6, 1))
    f = ExpressionMisfit(offsets, judged, labels, 0, weighted=False)
    wrong, right = np.array([0, 3, 1, 2]), np.array([0, 1, 2, 3])
    moved = wrong != right
    pooled = (f(wrong, moved) - f(right, moved)) / f(wrong, moved)
    assert pooled == pytest.approx((4 + 4 + 900 - 676) / (4 + 4 + 900)) and pooled < 0.3
    assert f.drop(wrong, right) == pytest.approx(1.0)


def test_shrunk_misfit_covariance_rows_are_bounded_on_large_databases():
    """Above covariance_rows / 0.75 candidate residuals a seeded draw of that many comes first, then
    the trim: at most covariance_rows residuals, the same ones on every call, none of identity i."""
    from rmm_torch.relabel.misfit import MisfitTable

    rng = np.random.default_rng(1)
    d2, d3, k = 60, 5, 8
    offsets = rng.normal(size=(d2, d3, k))
    judged = np.ones((d2, d3), bool)
    labels = np.tile(np.arange(d3), (d2, 1))
    table = MisfitTable(offsets, judged, labels, shrinkage=0.5, covariance_rows=40, seed=3)
    R = table.residuals_without(0)
    assert R.shape == (40, k) and np.array_equal(R, table.residuals_without(0))
    own = (offsets[0] - table.median_without(0)) * np.sqrt(table.weight)
    assert not any(np.allclose(r, o) for r in R for o in own)
    # 7 others x 5 = 35 rows, fewer than 40 / 0.75: no draw, only the trim (26 at or below the
    # 0.75 quantile of 35 distinct norms)
    small = MisfitTable(offsets[:8], judged[:8], labels[:8], shrinkage=0.5, covariance_rows=40)
    assert small.residuals_without(0).shape[0] == 26


@needs_sfm
@pytest.mark.slow
def test_thin_surrey_database_with_scans_restores_with_the_fixed_shrinkage():
    """Surrey 12 x 6, harder variant, 10% missing + 5% corrupt (scans), 25% permuted, seed 1: the
    choice of shrinkage by agreement (candidates [1, 0.5, 0.2, 0.1], the rule before the fixed 0.5)
    took 1 in both passes (6 against 4 identities agreeing, then 10 against 8) and restored 1 of
    the 3 permuted identities; 0.5 restores 2, and no correct identity changes either way."""
    from rmm_torch.metrics import relabelling_outcome
    from rmm_torch.synthetic import load_sfm

    syn = make_database(load_sfm(SFM), 12, 6, missing_rate=0.1, corrupt_rate=0.05, permuted_rate=0.25, seed=1,
                        performance_noise=0.25, spatial_variation=1.0)
    # the subspace fit named, not chosen: the same outcome (measured) at a third of the time
    result = RMMTrainer(RMMConfig(relabel=True, seed=1, runtime={"threads": 1},
                                  scans={"fit_method": "subspace"})).fit(syn.database)
    outcome = relabelling_outcome(result.permutation, syn.true_permutation, ~syn.database.missing)
    assert all(rep.misfit_shrinkage == 0.5 for rep in result.relabelling if not rep.skipped)
    assert outcome["restored"] >= 2 and outcome["correct_changed"] == 0


@needs_sfm
@pytest.mark.slow
def test_identity_whose_stand_ins_hide_its_labels_is_restored_by_misfit_and_residual():
    """Surrey 20 x 6, harder variant, 10% missing + 5% corrupt, 25% permuted, seed 1: identity 0
    has inputs 0 and 2 missing. With stand-ins in its missing slots E_C ranks its true labelling
    245th of the 720 (with its true missing shapes: 1st), while the expression misfit and the
    registered shapes' residual both rank it first; E_C's evidence rule kept it wrong (4 of the
    5 permuted identities restored, without MISSING_BY_RESIDUAL). The least-misfit labelling now
    stands on the misfit and the residual: 5 of 5, and no correct identity changes."""
    from rmm_torch.metrics import relabelling_outcome
    from rmm_torch.synthetic import load_sfm

    syn = make_database(load_sfm(SFM), 20, 6, missing_rate=0.1, corrupt_rate=0.05, permuted_rate=0.25, seed=1,
                        performance_noise=0.25, spatial_variation=1.0)
    assert syn.database.missing[0].tolist() == [True, False, True, False, False, False]
    # the subspace fit named, not chosen: the same outcome (measured) at less than half the time
    result = RMMTrainer(RMMConfig(relabel=True, seed=1, runtime={"threads": 1},
                                  scans={"fit_method": "subspace"})).fit(syn.database)
    outcome = relabelling_outcome(result.permutation, syn.true_permutation, ~syn.database.missing)
    assert outcome["permuted"] == 5 and outcome["restored"] == 5 and outcome["correct_changed"] == 0
    assert 0 in result.relabelling[0].misfit_moves


def test_missing_inputs_are_put_in_a_fixed_order_over_the_positions_they_hold():
    """Inputs without data are interchangeable (every energy is blind to their order), so their
    order is settled, not left to floating-point ties: one whose own position is among those the
    missing inputs hold keeps it, the others fill the rest in ascending order."""
    from rmm_torch.relabel.passes import settle_missing

    has_data = np.ones((4, 7), bool)
    has_data[0, [0, 3]] = False
    has_data[1, [1, 4]] = False
    has_data[2, 5] = False
    labels = np.array([[5, 3, 1, 0, 6, 4, 2],   # input 3 is at its own position's partner: swapped back
                       [0, 2, 1, 3, 5, 6, 4],   # inputs 1, 4 at positions 2, 6: neither own, ascending
                       [1, 0, 2, 3, 4, 6, 5],   # one missing input: nothing to order
                       [6, 5, 4, 3, 2, 1, 0]])  # no missing input
    settled = settle_missing(labels, has_data)
    assert settled.tolist() == [[5, 0, 1, 3, 6, 4, 2], [0, 2, 1, 3, 5, 6, 4], labels[2].tolist(), labels[3].tolist()]
    assert np.array_equal(settle_missing(settled, has_data), settled)
    swapped = labels.copy()
    swapped[1, [2, 6]] = [4, 1]
    assert np.array_equal(settle_missing(swapped, has_data), settled)
    # the registered inputs never move
    for i, (row, out) in enumerate(zip(labels, settled)):
        assert all(out[p] == row[p] for p in range(7) if has_data[i, row[p]])


def test_a_pass_settles_the_order_of_missing_inputs():
    """Start with identity 3's two missing inputs exchanged on a correctly labelled database: the
    pass gives them back their own positions and moves nothing else."""
    X = low_rank_tensor(d2=12, d3=5, seed=2)
    d2, d3, _ = X.shape
    registered = torch.ones(d2, d3, dtype=torch.bool)
    registered[3, [1, 4]] = False
    perm = torch.arange(d3).repeat(d2, 1)
    perm[3] = torch.tensor([0, 4, 2, 3, 1])
    report = relabel_pass(centred_gram(X), perm, d2, d3, seed=0, registered=registered)
    assert torch.equal(report.permutation, torch.arange(d3).repeat(d2, 1))


def test_a_relabelling_shared_by_every_identity_is_anchored_to_the_input_labels():
    """E_C and the misfit are blind to one relabelling of the positions applied to every
    identity; of those equivalent labellings the pass keeps the one that leaves the most inputs at
    their input labels (pinned ones first), so a consistent global exchange is undone."""
    from rmm_torch.relabel.passes import anchor_to_inputs

    judged = np.ones((12, 6), bool)
    labels = np.tile(np.array([0, 5, 2, 3, 4, 1]), (12, 1))  # Exp2 and Exp6 exchanged everywhere
    labels[3] = [1, 0, 2, 3, 4, 5]  # one identity with its own error
    anchored = anchor_to_inputs(labels, judged)
    assert anchored[[0, 1, 2, 4]].tolist() == [list(range(6))] * 4
    assert anchored[3].tolist() == [1, 5, 2, 3, 4, 0]  # the same relabelling applied to it
    X = low_rank_tensor(d2=12, d3=6, seed=1)
    G = centred_gram(X)
    assert labelled_compactness(G, torch.from_numpy(anchored), 12, 6) == \
        pytest.approx(labelled_compactness(G, torch.from_numpy(labels), 12, 6), abs=1e-9)
    # a tie keeps the positions; a pinned input outweighs every other
    half = np.tile(np.arange(6), (4, 1))
    half[:2, [1, 5]] = half[:2, [5, 1]]
    assert np.array_equal(anchor_to_inputs(half, np.ones((4, 6), bool)), half)
    pinned = np.zeros((4, 6), bool)
    pinned[0, 1] = True
    half[2:, [1, 5]] = half[2:, [5, 1]]
    half[0] = np.arange(6)
    assert anchor_to_inputs(half, np.ones((4, 6), bool))[0].tolist() == [0, 5, 2, 3, 4, 1]  # the majority
    assert anchor_to_inputs(half, np.ones((4, 6), bool), pinned)[0].tolist() == list(range(6))


@needs_sfm
@pytest.mark.slow
def test_surrey_database_relabelled_up_to_a_global_exchange_keeps_its_input_labels():
    """Surrey 12 x 6, 25% permuted, seed 5 (a seed the relabelling was not developed on): a group
    move exchanged Exp2 and Exp6 in 7 identities and every identity ended with them exchanged
    (0 of 3 restored, 9 of 9 correct identities changed); anchored to the input labels, 3 of 3 and
    none."""
    from rmm_torch.metrics import relabelling_outcome
    from rmm_torch.synthetic import load_sfm

    syn = make_database(load_sfm(SFM), 12, 6, permuted_rate=0.25, seed=5, performance_noise=0.25)
    result = RMMTrainer(RMMConfig(relabel=True, seed=5, runtime={"threads": 1})).fit(syn.database)
    outcome = relabelling_outcome(result.permutation, syn.true_permutation)
    assert outcome["restored"] == 3 and outcome["correct_changed"] == 0


@needs_sfm
@pytest.mark.slow
def test_a_large_misfit_drop_restores_an_identity_against_e_c():
    """Surrey 20 x 6, harder variant, fully registered, 25% permuted, held-out seed 6: identity 2's
    true labelling is its least-misfit one (a drop of 0.67 against its input labels), but E_C
    prefers the wrong input labels by 0.011 (56-113x the evidence margin), so the misfit move
    needing E_C's gain left it (4 of 5 restored). With MISFIT_OVERRIDE the misfit decides
    there: 5 of 5, and no correct identity changes."""
    from rmm_torch.metrics import relabelling_outcome
    from rmm_torch.synthetic import load_sfm

    syn = make_database(load_sfm(SFM), 20, 6, permuted_rate=0.25, seed=6, performance_noise=0.25,
                        spatial_variation=1.0)
    result = RMMTrainer(RMMConfig(relabel=True, seed=6, runtime={"threads": 1})).fit(syn.database)
    outcome = relabelling_outcome(result.permutation, syn.true_permutation)
    assert outcome["restored"] == 5 and outcome["correct_changed"] == 0
    assert 2 in result.relabelling[0].misfit_moves

