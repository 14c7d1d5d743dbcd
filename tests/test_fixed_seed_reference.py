"""
Moving code must not move numbers: a fixed-seed eager run equals its recorded reference bit for bit on the
kernels that recorded it, and its tolerance twin holds on any kernels.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.fixed_seed_reference import CASES, REFERENCE, platform, run

#: one ulp on every parameter before the fixed-buffer updates moved them by at most 5e-7 (measured)
ATOL, RTOL = 1e-4, 1e-3


def recorded(case: str) -> dict[str, np.ndarray]:
    reference = np.load(REFERENCE)
    return {k: reference[k] for k in reference.files if k.startswith(f"{case}/")}


@pytest.mark.parametrize("case", list(CASES))
def test_equal_to_the_recorded_run_bit_for_bit(case: str) -> None:
    reference = np.load(REFERENCE)
    if str(reference["platform"]) != platform():
        # other CPU kernels or another torch give other rounding: the comparison would measure the machine
        pytest.skip(f"reference recorded on {reference['platform']}, this machine is {platform()}")
    expected = recorded(case)
    got = run(case)
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        np.testing.assert_array_equal(got[key], value, err_msg=key, strict=True)


def test_close_to_the_recorded_updates_on_any_kernels() -> None:
    """
    The tolerance twin: the fixed-buffer updates (fast phase, online, reference phase) within rounding of the
    record on whatever kernels run them; a change of the update itself (a mask, a loss) moves them far more.
    """
    expected = recorded("fixed_buffer")
    got = run("fixed_buffer")
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        np.testing.assert_allclose(got[key], value, rtol=RTOL, atol=ATOL, err_msg=key)


def test_counters_equal_the_recorded_run_on_any_kernels() -> None:
    """Fixed N: the env steps, phases and updates do not depend on rounding, so they hold everywhere."""
    expected = {k: v for k, v in recorded("fixed_n").items() if "/counter/" in k}
    got = run("fixed_n")
    for key, value in expected.items():
        assert int(got[key]) == int(value), key
