"""What the self-validation ranks estimators by, and that its choice holds on faces it was not
tuned to (#20 item 6)."""
import math

import numpy as np
import pytest
import torch

from conftest import SFM, needs_sfm
from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.completion import Estimator, SelfValidator, complete
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import make_database


def test_scores_from_gram_blocks_equal_those_of_the_completed_coordinates():
    """Per hidden shape its RMS per-vertex error, from Gram blocks alone, equals that of the
    completed coordinates; the typical error is the mean of the best three quarters, the RMS over
    all of them."""
    syn = make_database(None, 10, 5, missing_rate=0.1, seed=4, performance_noise=0.25, spatial_variation=1.0)
    sv = SelfValidator(syn.database, folds=4, seed=2)
    est = Estimator("interaction", (2, 2))
    per_shape = sv.vertex_errors(est).pow(2).mean(dim=1).sqrt()  # [H] from coordinates
    assert torch.allclose(sv.hidden_errors(est), per_shape, atol=1e-9)
    best = per_shape.sort().values[:math.ceil(0.75 * per_shape.numel())]
    assert sv.typical_error(est) == pytest.approx(float(best.mean()), rel=1e-9)
    assert sv.score(est) == sv.typical_error(est)
    assert sv.rms_error(est) == pytest.approx(math.sqrt(float(per_shape.pow(2).mean())), rel=1e-9)
    assert sv.score(est, "rms") == sv.rms_error(est)
    assert SelfValidator(syn.database, folds=4, seed=2, score="rms").score(est) == sv.rms_error(est)


def _two_estimators(errors_a, errors_b):
    """A validator with 12 hidden shapes whose per-shape errors for the additive fit (a) and an
    interaction (b) are the given ones."""
    sv = SelfValidator(make_database(None, 6, 4, missing_rate=0.0, seed=1).database, folds=2, fraction=0.25, seed=0)
    a, b = Estimator("interaction", (0, 0)), Estimator("interaction", (1, 1))
    assert sv.hidden_errors(a).numel() == 12
    sv._errors[a] = torch.tensor(errors_a, dtype=torch.float64)
    sv._errors[b] = torch.tensor(errors_b, dtype=torch.float64)
    return sv, a, b


def test_a_few_badly_predicted_shapes_do_not_decide_the_typical_ranking():
    """Estimator a is better on 10 of 12 shapes and 10x worse on two: the RMS prefers b, the
    typical error a; each validator chooses by its own score, or by the one asked for."""
    sv, a, b = _two_estimators([1.0] * 10 + [10.0, 10.0], [1.5] * 12)
    assert sv.rms_error(a) > sv.rms_error(b) and sv.typical_error(a) < sv.typical_error(b)
    assert sv.choose([a, b]).chosen == a and sv.choose([a, b]).score == "typical"
    assert sv.choose([a, b], score="rms").chosen == b
    assert sv.choose([a, b]).as_dict()["score"] == "typical"


def test_unknown_scores_are_refused():
    db = make_database(None, 6, 4, missing_rate=0.0, seed=1).database
    with pytest.raises(ValueError, match="score must be one of"):
        SelfValidator(db, score="median")
    with pytest.raises(ValueError, match="score must be one of"):
        SelfValidator(db).choose(score="mean")
    from rmm_torch import RMMConfig
    with pytest.raises(ValueError, match="estimate.validation_score"):
        RMMConfig(estimate={"validation_score": "best"}).validate()


def test_relabelling_starts_from_the_rms_choice_and_the_result_uses_the_typical_one(monkeypatch):
    """With relabelling, the estimate it starts from is chosen by the RMS error; with no label
    changed, the result's estimator is the typical error's choice on the same validation (no second
    one); without relabelling, the typical error's choice directly."""
    import rmm_torch.completion.estimate as initial

    syn = make_database(None, 10, 5, missing_rate=0.15, seed=2, performance_noise=0.25)
    db = syn.database
    typical = SelfValidator(db, 5, 0.05, 0).choose()
    rms = SelfValidator(db, 5, 0.05, 0, score="rms").choose()
    assert typical.chosen != rms.chosen  # the case this test is about
    built = []
    real = initial.SelfValidator

    def counting(*args, **kwargs):
        built.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(initial, "SelfValidator", counting)
    seen = []
    import rmm_torch.relabel.stage as relabel_stage
    real_relabel = relabel_stage.relabel

    def spy(state, *args, **kwargs):
        seen.append(state.estimate.estimator)
        return real_relabel(state, *args, **kwargs)

    monkeypatch.setattr(relabel_stage, "relabel", spy)
    res = RMMTrainer(RMMConfig(relabel=True)).fit(db)
    assert seen == [rms.chosen] and not any(p.changes and any(c.accepted for c in p.changes) for p in res.relabelling)
    assert res.validation.chosen == typical.chosen and res.validation.score == "typical" and len(built) == 1
    assert torch.allclose(res.shapes, complete(db, typical.chosen), atol=1e-9)  # thread counts round differently
    plain = RMMTrainer(RMMConfig()).fit(db)
    assert plain.validation.chosen == typical.chosen and torch.allclose(plain.shapes, res.shapes, atol=1e-9)


@needs_sfm
@pytest.mark.parametrize("seed", [1])
def test_interaction_chosen_where_it_pays_on_the_harder_surrey_variant(seed):
    """Surrey model, 12 x 6, harder variant (expressions that differ per identity in space), 10%
    missing: the interaction beats the additive fit by more than 10% on the missing shapes. Ranked
    by the RMS error, the self-validation kept the additive fit (3.83 mm); by the typical error it
    chooses an interaction, at least 10% better than the additive fit against the truth, and its
    estimate of the median error stays within 25%."""
    from rmm_torch.synthetic import load_sfm

    syn = make_database(load_sfm(SFM), 12, 6, missing_rate=0.1, seed=seed, performance_noise=0.25,
                        spatial_variation=1.0)
    db, truth = syn.database, syn.truth

    def error(shapes):
        return float(np.median(completion_errors(shapes, truth, db.missing)["per_shape_mean"]))

    additive = error(complete(db, Estimator("additive")))
    result = RMMTrainer(RMMConfig(seed=seed, runtime={"threads": 1})).fit(db)
    assert result.validation is not None and result.validation.chosen.kind == "interaction"
    assert result.validation.chosen.ranks != (0, 0)
    assert error(result.shapes) < 0.9 * additive
    true_median = completion_errors(result.shapes, truth, db.missing)["median"]
    assert 0.75 < result.validation.estimated_median_error / true_median < 1.25



@needs_sfm
@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3])
def test_where_the_additive_fit_is_kept_no_rank_beats_it_over_other_draws_of_the_missing_shapes(seed):
    """Surrey model, 12 x 6, harder variant, 10% missing, seeds 2 and 3: on the 7 given missing
    shapes the oracle's best rank beats the additive fit by 22-27%, and the default keeps the
    additive fit. Those are 7 shapes: over 10 other draws of as many missing shapes from the same
    faces (the truth written back) no rank of the grid beats the additive fit's mean error by 10%,
    and the default's estimate lies within 25% of the additive fit's median error over the draws
    (docs/completion.md; ``scripts/bench_completion_choice.py --resample``)."""
    from rmm_torch.completion import rank_grid, registered_gram
    from rmm_torch.synthetic import load_sfm, redrawn_missing

    syn = make_database(load_sfm(SFM), 12, 6, missing_rate=0.1, seed=seed, performance_noise=0.25,
                        spatial_variation=1.0)
    result = RMMTrainer(RMMConfig(seed=seed, runtime={"threads": 1})).fit(syn.database)
    assert result.validation is not None and str(result.validation.chosen) == "additive"
    grid2, grid3 = rank_grid(12, 6)
    ranks = [(r2, r3) for r2 in grid2 for r3 in grid3]
    additive, interaction, medians = [], {r: [] for r in ranks}, []
    for db, missing in redrawn_missing(syn, 10, seed + 104729):
        gram = registered_gram(db)[1]
        shapes = complete(db, Estimator("additive"), gram)
        errors = completion_errors(shapes, syn.truth, missing)
        additive.append(float(np.median(errors["per_shape_mean"])))
        medians.append(errors["median"])
        for r in ranks:
            shapes = complete(db, Estimator("interaction", r), gram)
            interaction[r].append(float(np.median(completion_errors(shapes, syn.truth, missing)["per_shape_mean"])))
    best = min(np.mean(v) for v in interaction.values())
    assert best > 0.9 * np.mean(additive)
    assert 0.75 < result.validation.estimated_median_error / float(np.median(medians)) < 1.25

def test_ranks_whose_core_the_folds_cannot_determine_are_not_offered():
    """Built-in 12 x 6, harder variant, 10% missing: the fold with the fewest kept shapes leaves 44
    interaction residuals per coordinate, so ranks with r2 r3 >= 44 ((11, 4), (11, 5)) leave the
    hidden shapes undetermined; offered, (11, 5) validated at 2.8e4 / 2.6e6 mm and (11, 4) at 3.8e3 /
    50 mm (seeds 1 / 2), against 2.3-2.5 mm for the additive fit. None is offered now, the
    worst candidate stays within a few times the additive fit, and the choice is the same."""
    for seed in (1, 2):
        syn = make_database(None, 12, 6, missing_rate=0.1, seed=seed, performance_noise=0.25, spatial_variation=1.0)
        validator = SelfValidator(syn.database, seed=seed)
        limit = validator.identifiable_core()
        assert limit == min(int((validator.registered & ~hide).sum()) for hide in validator.folds) - 17 == 44
        report = validator.choose()
        offered = [tuple(int(r) for r in name[len("interaction("):-1].split(","))
                   for name in report.scores if name.startswith("interaction(")]
        assert offered and all(r2 * r3 < limit for r2, r3 in offered)
        assert max(report.scores.values()) < 10 * report.scores["additive"]
        lifted = SelfValidator(syn.database, seed=seed)
        lifted.identifiable_core = lambda: 10 ** 9  # the search as before
        before = lifted.choose()
        assert max(before.scores.values()) > 1e3 * before.scores["additive"]
        assert before.chosen == report.chosen


def test_a_joined_database_has_a_missing_block_and_random_holes_have_none():
    """Two groups joined (8 identities x 6 expressions, 6 more with the first 3): the block is the
    last three expressions; random holes (30%) and a complete database have none."""
    from rmm_torch.completion.validation import missing_block
    from rmm_torch.synthetic import make_joined_database

    joined = make_joined_database(None, (8, 6), (6, 3), seed=1).database
    assert missing_block(joined.registered).tolist() == [False] * 3 + [True] * 3
    # random holes besides the block: the block still holds most missing slots
    noisy = make_joined_database(None, (8, 6), (6, 3), missing_rate=0.05, seed=1).database
    assert missing_block(noisy.registered).tolist() == [False] * 3 + [True] * 3
    assert missing_block(make_database(None, 10, 5, missing_rate=0.3, seed=3).database.registered) is None
    assert missing_block(torch.ones(4, 3, dtype=torch.bool)) is None


def test_folds_of_a_joined_database_hide_the_block_in_whole_identities():
    """Each fold hides exactly the block's expressions of whole identities that show them all; the
    folds are disjoint, every expression keeps a registered shape, and ``holes="random"`` gives
    the random folds of a database without a block."""
    from rmm_torch.completion.validation import validation_folds
    from rmm_torch.synthetic import make_joined_database

    db = make_joined_database(None, (10, 6), (8, 2), seed=2).database
    block = torch.tensor([False, False, True, True, True, True])
    folds = validation_folds(db.registered, 5, 0.1, seed=0)
    # about 10% of the slots a fold, in blocks of 4: 3 identities, until the 10 full ones run out
    assert [int(hide.any(1).sum()) for hide in folds] == [3, 3, 3, 1]
    seen = torch.zeros_like(db.registered)
    for hide in folds:
        rows = hide.any(1)
        assert (hide[rows] == block).all() and not rows[10:].any()  # full-group identities only
        assert (db.registered & ~hide).any(0).all() and not (hide & seen).any()
        seen |= hide
    random = validation_folds(db.registered, 5, 0.1, seed=0, holes="random")
    assert any((hide.any(1) & (hide != block).any(1)).any() for hide in random)


def test_an_interaction_worse_per_vertex_than_the_additive_fit_is_not_chosen():
    """The search prefers the interaction b (its typical score is lower); the guard keeps it only
    where its validated per-vertex median is not above the additive fit's, and reports the latter."""
    sv, a, b = _two_estimators([1.0] * 12, [0.5] * 12)
    sv._search = lambda max_rank, score: b
    n = sv.n
    medians = {a: 1.0, b: 1.2}
    sv.vertex_errors = lambda est: torch.full((12, n), medians[est], dtype=torch.float64)
    report = sv.choose()
    assert report.chosen == a and report.additive_median_error == 1.0 and report.estimated_median_error == 1.0
    assert sv.choose(guard=False).chosen == b  # the stages that compare every shape choose by the score
    medians[b] = 0.8
    report = sv.choose()
    assert report.chosen == b and report.estimated_median_error == pytest.approx(0.8)
    assert report.as_dict()["additive_median_error_mm"] == 1.0
