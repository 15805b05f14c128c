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


@needs_example
def test_reference_example_run(tmp_path):
    proc = run(["data=reference_layout", f"data.root={EXAMPLE}", "metrics.specificity_samples=100"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert len(list((tmp_path / "run" / "shapes").glob("*.off"))) == 12
