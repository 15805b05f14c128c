"""Every experiment config composes with Hydra's compose API and runs on a tiny synthetic database."""
import json

import pytest
from hydra import compose, initialize_config_dir

from rmm_torch.cli.train import CONF_DIR, run
from rmm_torch.relabel.misfit import MISFIT_SHRINKAGE
from rmm_torch.report import main as report_main

EXPERIMENTS = sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))
TINY = ["data.identities=8", "data.expressions=4", "metrics.specificity_samples=50"]


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


def test_every_experiment_is_there():
    assert set(EXPERIMENTS) >= {"missing", "corrupt", "relabel", "full", "correspondence"}


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_runs(name, tmp_path):
    cfg = compose_cfg([f"experiment={name}"] + TINY)
    assert cfg.data.kind == "synthetic"
    metrics = run(cfg, tmp_path)
    assert (tmp_path / "model.npz").is_file() and (tmp_path / "report" / "model_quality.png").is_file()
    assert len(list((tmp_path / "shapes").glob("*.off"))) == 32
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["data"]["missing_rate"] == cfg.data.missing_rate
    order = [st["stage"] for st in saved["stages"]]  # every stage that ran, in order, with its report
    stages = {st["stage"]: st for st in saved["stages"]}
    assert order == ["estimate"] + (["relabel_evidence", "relabel", "estimate_again"] if cfg.trainer.relabel else []) + (
        ["audit"] if cfg.trainer.audit.suspects != "off" else []) + (
        ["correspondence"] if cfg.trainer.vertex_correspondence else []) + ["scans", "shape_wise", "error_estimates"]
    # every completed slot (missing and corrupt, input names) has its estimated error
    completed = {c["name"]: c["estimated_error_mm"] for c in stages["error_estimates"]["completed_slots"]}
    unknown = saved["database"].split(" registered, ")[1]
    assert len(completed) == sum(int(w) for w in unknown.replace(",", "").split() if w.isdigit())
    assert all(v > 0 for v in completed.values())
    against_truth = saved.get("error_estimates_vs_truth", {"per_shape": []})  # absent with nothing completed
    assert len(against_truth["per_shape"]) == len(completed)
    if "audit" in stages:  # every registered slot has a verdict (or the audit says why not)
        registered = int(saved["database"].split(" registered")[0].rsplit(" ", 1)[1])
        assert stages["audit"]["skipped"] or sum(stages["audit"]["counts"].values()) == registered
    if cfg.trainer.relabel:
        assert "permutation" in saved and stages["relabel"]["permutation"] == saved["permutation"]
        names = {f"Id_{i + 1}_Exp*" for i in range(8)}
        for rep in stages["relabel"]["passes"]:  # what the misfit rule did, by identity name
            assert set(rep["left_alone"]) <= names and set(rep["least_misfit_labelling"]) <= names
            assert all(not drop >= 0.3 for drop in rep["left_alone"].values())
            if not rep["skipped"]:  # the misfit's shrinkage is one of its candidates, with their counts
                assert set(rep["misfit_agreement"]) == {str(float(a)) for a in MISFIT_SHRINKAGE}
                assert str(rep["misfit_shrinkage"]) in rep["misfit_agreement"]
        outcome = saved["relabelling_outcome"]
        assert outcome["permuted"] + outcome["correct"] == 8 and 0 <= outcome["restored"] <= outcome["permuted"]
        # the written collection lists, expression-major, the input file now at each position
        lines = (tmp_path / "FileCollection.txt").read_text().splitlines()[2:]
        perm = saved["permutation"]
        assert lines == [f"Id_{i + 1}_Exp{perm[i][e] + 1}.off" for e in range(4) for i in range(8)]
    if cfg.trainer.vertex_correspondence:
        corr = saved["correspondence_error_mm"]
        assert corr["mean_after"] < corr["mean_before"] + 0.3 and len(corr["after"]) == 32
    if cfg.data.corrupt_rate > 0:
        assert saved["database"].count("corrupt") and stages["scans"]["corrupt_scans"]
    if cfg.data.missing_rate > 0 or cfg.data.corrupt_rate > 0:
        assert "completion_error_mm" in metrics and (tmp_path / "report" / "error_faces.png").is_file()


def test_report_over_a_sweep_draws_error_vs_rate(tmp_path, capsys):
    dirs = []
    for rate in (0.1, 0.3):
        d = tmp_path / f"run_{rate}"
        run(compose_cfg(["experiment=missing", f"data.missing_rate={rate}"] + TINY), d)
        dirs.append(str(d))
    (tmp_path / "multirun.yaml").write_text("hydra: {}\n")  # what a shell glob over a multirun dir also yields
    report_main(dirs + [str(tmp_path / "multirun.yaml"), "--out", str(tmp_path / "fig")])
    assert (tmp_path / "fig" / "error_vs_rate.png").is_file()
    assert (tmp_path / "fig" / "components_for_90.png").is_file()
    assert "error_vs_rate.png" in capsys.readouterr().out


def test_report_refuses_a_dir_without_metrics(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        report_main([str(tmp_path)])
    assert exc.value.code == 2 and "no metrics.json" in capsys.readouterr().err


def test_report_skips_a_failed_run_dir_with_a_warning(tmp_path, caplog):
    good = tmp_path / "good"
    run(compose_cfg(["experiment=missing"] + TINY), good)
    failed = tmp_path / "failed"
    failed.mkdir()
    report_main([str(good), str(failed), "--out", str(tmp_path / "fig")])
    assert (tmp_path / "fig" / "components_for_90.png").is_file()
    assert "skipped" in caplog.text and str(failed) in caplog.text and "no metrics.json" in caplog.text
