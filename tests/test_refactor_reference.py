"""Moving code must not move numbers: a fixed-seed eager run equals its recorded reference bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from tests.refactor_reference import CASES, REFERENCE, platform, run


@pytest.mark.parametrize("case", list(CASES))
def test_equal_to_the_recorded_run_bit_for_bit(case: str) -> None:
    reference = np.load(REFERENCE)
    if str(reference["platform"]) != platform():
        # other CPU kernels or another torch give other rounding: the comparison would measure the machine
        pytest.skip(f"reference recorded on {reference['platform']}, this machine is {platform()}")
    expected = {k: reference[k] for k in reference.files if k.startswith(f"{case}/")}
    got = run(case)
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        np.testing.assert_array_equal(got[key], value, err_msg=key, strict=True)
