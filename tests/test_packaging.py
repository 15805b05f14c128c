"""The wheel carries its configuration: installed into a fresh venv, rmm-train and rmm-report run
from an empty folder outside the checkout."""
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_runs_from_an_empty_folder(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheels),
                    str(ROOT)], check=True, capture_output=True, timeout=300)
    wheel, = wheels.glob("rmm_torch-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    purelib = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  check=True, capture_output=True, text=True).stdout.strip())
    # rmm_torch from the wheel alone; its dependencies (torch, hydra, ...) from this interpreter's
    # site-packages, added as a plain path (so this venv's editable finder of the checkout is not loaded)
    deps = [p for p in {sysconfig.get_paths()["purelib"], *site.getsitepackages()} if Path(p).is_dir()]
    (purelib / "deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-compile", "--target",
                    str(purelib), str(wheel)], check=True, capture_output=True, timeout=300)
    empty = tmp_path / "empty"
    empty.mkdir()
    where = subprocess.run([str(python), "-c", "import rmm_torch, rmm_torch.conf; print(rmm_torch.conf.__file__)"],
                           cwd=empty, check=True, capture_output=True, text=True).stdout
    assert str(purelib) in where and str(ROOT) not in where
    train = [str(python), "-c", "from rmm_torch.cli.train import main; main()"]
    proc = subprocess.run(train + ["data.identities=4", "data.expressions=3", "trainer.outer_iterations=0",
                                   "metrics.specificity_samples=20", "hydra.run.dir=run"],
                          cwd=empty, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert (empty / "run" / "model.npz").is_file() and (empty / "run" / "metrics.json").is_file()
    report = [str(python), "-c", "from rmm_torch.report import main; main()"]
    proc = subprocess.run(report + ["run", "--out", "fig"], cwd=empty, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert list((empty / "fig").glob("*.png"))
