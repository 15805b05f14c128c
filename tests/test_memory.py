"""Peak resident memory per stage: the meter sees an allocation made and freed inside its block,
and every stage of a fit reports its peak in the result, the run summary and metrics.json."""
import numpy as np
import pytest

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.evaluate import evaluate, summary
from rmm_torch.memory import StagePeak, resident_mb
from rmm_torch.synthetic import make_database

needs_proc = pytest.mark.skipif(resident_mb() is None, reason="no /proc/self/statm to sample")


@needs_proc
def test_the_meter_sees_a_block_freed_before_it_ends():
    """Known answer: 400 MB touched for 0.2 s and freed inside the block raise its peak by about
    400 MB, though the resident set is back down when the block ends."""
    import time
    before = resident_mb()
    with StagePeak() as meter:
        block = np.ones(50_000_000)  # 400 MB, every page touched
        time.sleep(0.2)
        del block
    assert meter.peak_mb > before + 350
    assert resident_mb() < meter.peak_mb - 300


def test_every_stage_reports_its_peak_memory():
    db = make_database(None, 6, 3, missing_rate=0.1, seed=2).database
    res = RMMTrainer(RMMConfig()).fit(db)
    assert set(res.stage_peak_mb) == set(res.stage_seconds) and all(v > 10 for v in res.stage_peak_mb.values())
    metrics = evaluate(res, db, samples=10)
    assert all(st["peak_memory_mb"] == res.stage_peak_mb[st["stage"]] for st in metrics["stages"])
    line = next(x for x in summary(res, db, metrics) if "peak resident memory" in x)
    assert all(f"{name} " in line for name in res.stage_seconds) and " MB" in line
