import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from rmm_torch import DataError, RMMConfig, RMMTrainer
from rmm_torch.synthetic import make_database

RMM_TRAIN = [sys.executable, "-m", "rmm_torch.cli.train"]


def paper(**kw):
    """The paper's settings, short L-BFGS runs, one thread: a resumed run equals the uninterrupted
    one at the same thread count (the default count follows the load, which changes between runs)."""
    kw["shape_wise"] = {"lbfgs": {"max_eval": 10}, **kw.get("shape_wise", {})}
    kw["runtime"] = {"threads": 1, **kw.get("runtime", {})}
    return RMMConfig.paper(**kw)


def test_resume_from_checkpoint_equals_uninterrupted_run(tmp_path):
    db = make_database(None, 10, 5, missing_rate=0.2, seed=1).database
    full = RMMTrainer(paper(outer_iterations=4)).fit(db)
    ckpt = tmp_path / "c.pt"
    part = RMMTrainer(paper(outer_iterations=2, runtime={"checkpoint": str(ckpt)})).fit(db)
    assert not torch.equal(part.shapes, full.shapes)
    resumed = RMMTrainer(paper(outer_iterations=4)).fit(db, resume_from=ckpt)
    assert torch.equal(resumed.shapes, full.shapes)
    assert [h["iteration"] for h in resumed.history] == [1, 2, 3, 4]


def test_checkpoint_must_match_database_and_settings(tmp_path):
    db = make_database(None, 8, 4, missing_rate=0.2, seed=2).database
    ckpt = tmp_path / "c.pt"
    RMMTrainer(paper(outer_iterations=1, runtime={"checkpoint": str(ckpt)})).fit(db)
    with pytest.raises(DataError, match="other settings.*w_reg"):
        RMMTrainer(paper(outer_iterations=2, shape_wise={"w_reg": 5.0})).fit(db, resume_from=ckpt)
    other = make_database(None, 8, 4, missing_rate=0.2, seed=3).database
    with pytest.raises(DataError, match="different database"):
        RMMTrainer(paper(outer_iterations=2)).fit(other, resume_from=ckpt)
    broken = tmp_path / "broken.pt"
    broken.write_bytes(ckpt.read_bytes()[:100])
    with pytest.raises(DataError, match="broken.pt: not a readable"):
        RMMTrainer(paper(outer_iterations=2)).fit(db, resume_from=broken)
    with pytest.raises(DataError, match="no checkpoint"):
        RMMTrainer(paper(outer_iterations=2)).fit(db, resume_from=tmp_path / "absent.pt")


def test_cli_run_killed_after_first_checkpoint_resumes_to_the_same_result(tmp_path):
    args = ["trainer=paper", "data.identities=16", "data.expressions=6", "data.missing_rate=0.3",
            "trainer.outer_iterations=5", "trainer.shape_wise.lbfgs.max_eval=30", "metrics.specificity_samples=50",
            "trainer.runtime.threads=1"]
    done = subprocess.run(RMM_TRAIN + args + [f"hydra.run.dir={tmp_path / 'full'}"], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    assert not (tmp_path / "full" / "checkpoint.pt").exists()
    killed_dir = tmp_path / "killed"
    proc = subprocess.Popen(RMM_TRAIN + args + [f"hydra.run.dir={killed_dir}"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not (killed_dir / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before its first checkpoint could be interrupted"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL and not (killed_dir / "shapes.npz").exists()
    resumed = subprocess.run(RMM_TRAIN + args + ["resume=true", f"hydra.run.dir={killed_dir}"], capture_output=True,
                             text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    a = np.load(tmp_path / "full" / "shapes.npz")["shapes"]
    b = np.load(killed_dir / "shapes.npz")["shapes"]
    assert np.abs(a - b).max() <= 1e-9


def test_cli_resume_without_checkpoint_is_a_one_line_error(tmp_path):
    proc = subprocess.run(RMM_TRAIN + ["resume=true", f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 2 and "no checkpoint to resume from" in proc.stderr and "Traceback" not in proc.stderr


def test_resume_with_vertex_correspondence_equals_uninterrupted_run(tmp_path, monkeypatch):
    """The re-parametrisation state (z, R, t, local spline expansions, re-parametrised registered
    shapes) travels through the checkpoint."""
    import rmm_torch.correspondence.paper as paper_criterion

    monkeypatch.setattr(paper_criterion, "SUB_RUNS", 2)  # short visits
    monkeypatch.setattr(paper_criterion, "SUB_RUN_EVALS", 5)
    syn = make_database(None, 5, 3, missing_rate=0.1, drifted_rate=0.3, seed=4)
    cfg = dict(vertex_correspondence=True)
    full = RMMTrainer(paper(outer_iterations=2, **cfg)).fit(syn.database)
    ckpt = tmp_path / "c.pt"
    part = RMMTrainer(paper(outer_iterations=1, runtime={"checkpoint": str(ckpt)}, **cfg)).fit(syn.database)
    assert not torch.equal(part.shapes, full.shapes)
    resumed = RMMTrainer(paper(outer_iterations=2, **cfg)).fit(syn.database, resume_from=ckpt)
    assert torch.equal(resumed.shapes, full.shapes)
    assert not torch.equal(full.shapes[syn.database.registered], syn.database.shapes[syn.database.registered])
