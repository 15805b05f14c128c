"""Every result stays what it was: fresh runs of the golden cases (tests/golden_cases.py) against
tests/golden/golden.json (the shapes to 1e-9 mm, the permutation, the chosen estimator, the scan-fit
choice, the metrics). Cases whose data (../shared) is absent are skipped."""
import json

import pytest

import golden_cases

GOLDEN = json.loads(golden_cases.GOLDEN.read_text())


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(golden_cases.CASES))
def test_golden_case_is_unchanged(name):
    if not golden_cases.available(name):
        pytest.skip(f"{name}: its data (../shared/data) is absent")
    assert name in GOLDEN, f"{name}: not recorded (python tests/golden_cases.py --write {name})"
    diff = golden_cases.differences(GOLDEN[name], golden_cases.run_case(name))
    assert not diff, f"{name}:\n" + "\n".join(diff[:40])
