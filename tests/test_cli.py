import json
import subprocess
import sys

from conftest import EXAMPLE, needs_example

RMM_TRAIN = [sys.executable, "-m", "rmm_torch.cli.train"]


def run(args, tmp_path):
    return subprocess.run(RMM_TRAIN + args + [f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True,
                          timeout=600)


def test_demo_run_writes_all_outputs(tmp_path):
    proc = run(["data.identities=5", "data.expressions=4", "data.missing_rate=0.2", "metrics.specificity_samples=100"],
               tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "run"
    assert (out / "model.npz").is_file() and (out / "FileCollection.txt").is_file()
    assert len(list((out / "shapes").glob("*.off"))) == 20
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"compactness", "generalization", "specificity", "completion_error_mm"} <= set(metrics)
    assert list((out / "tb").glob("events.*"))
    assert not (out / ".staging").exists()
    assert "TensorBoard" in proc.stdout


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    proc = run(["data=reference_layout", f"data.root={tmp_path / 'nowhere'}"], tmp_path)
    assert proc.returncode == 2
    assert "does not exist" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run" / "model.npz").exists()
    # the run's own log says why it failed
    assert "rmm-train: error:" in (tmp_path / "run" / "train.log").read_text()


def test_paper_mode_summary_names_the_shape_wise_pass(tmp_path):
    proc = run(["trainer=paper", "trainer.outer_iterations=1", "trainer.shape_wise.lbfgs.max_eval=5",
                "data.identities=5", "data.expressions=3", "metrics.specificity_samples=20"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "estimator: avs + the shape-wise pass (1 outer iterations)" in proc.stdout


@needs_example
def test_reference_example_run(tmp_path):
    proc = run(["data=reference_layout", f"data.root={EXAMPLE}", "metrics.specificity_samples=100"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert len(list((tmp_path / "run" / "shapes").glob("*.off"))) == 12
    # on these real faces the self-validation picks the model fit for the corrupt scan (docs/scans.md)
    assert "scan fit: both (chosen by self-validation on 6 simulated scans" in proc.stdout
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    scans = next(st for st in metrics["stages"] if st["stage"] == "scans")
    assert scans["scan_fit_choice"]["fit_method"] == "both"
    assert "model" in scans["corrupt_scans"]["Id_4_Exp2.off"]["fit"]


def test_help_is_the_projects_own():
    proc = subprocess.run(RMM_TRAIN + ["--help"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0
    assert "Experiments (experiment=...)" in proc.stdout and "reference_layout" in proc.stdout
    assert "Powered by Hydra" not in proc.stdout and "rmm_config" not in proc.stdout
