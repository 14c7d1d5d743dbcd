"""Every ``python`` example in docs/ runs as written (in a scratch folder)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: what an example expects to exist, made first in the scratch folder: docs/zoo.md's recipe for
#: stale trials needs a study with one (an interrupted RUNNING trial), and must mark it failed
SETUP = {
    ("zoo.md", 0): """
import os, optuna
os.makedirs("logs")
storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend("logs/speq-hopper.log"))
optuna.create_study(study_name="speq-hopper", storage=storage).ask()
""",
    # the export recipe reads a finished study's best trial
    ("zoo.md", 1): """
import optuna
from optuna.distributions import FloatDistribution, IntDistribution
study = optuna.create_study(study_name="speq-hopper", storage="sqlite:///speq-hopper.db", direction="maximize")
dists = {"stabilization_freq": IntDistribution(1000, 50000, log=True), "dropout_rate": FloatDistribution(1e-4, 0.2, log=True)}
params = {"stabilization_freq": 5000, "dropout_rate": 0.01}
study.add_trial(optuna.trial.create_trial(params=params, distributions=dists, value=3000.0))
""",
}
CHECK = {
    ("zoo.md", 0): """
assert [t.state for t in study.get_trials()] == [optuna.trial.TrialState.FAIL]
""",
    ("zoo.md", 1): """
assert convert_speq_params(study.best_trial.params) == {"stabilization_freq": 5000, "policy_kwargs": {"dropout_rate": 0.01}}
""",
}


#: examples run elsewhere, as part of a test that asserts more than that they run
RUN_ELSEWHERE = {("speq.md", 0): "tests/test_learning.py runs it as the learning test"}


def example(page: str, index: int) -> str:
    """The ``index``-th ``python`` example of ``docs/<page>``."""
    return next(code for p, i, code in EXAMPLES if (p, i) == (page, index))


def _examples() -> list[tuple[str, int, str]]:
    found = []
    for page in sorted([*(ROOT / "docs").glob("*.md"), *(ROOT / "docs" / "results").glob("*.md")]):
        blocks = re.findall(r"^```python\n(.*?)^```", page.read_text(), flags=re.MULTILINE | re.DOTALL)
        found += [(page.name, index, code) for index, code in enumerate(blocks)]
    return found


EXAMPLES = _examples()


def test_the_docs_have_examples() -> None:
    pages = {page for page, _, _ in EXAMPLES}
    assert {"speq.md", "adaptive.md", "harness.md"} <= pages


@pytest.mark.parametrize(("page", "index", "code"), EXAMPLES, ids=[f"{p}-{i}" for p, i, _ in EXAMPLES])
def test_docs_example_runs(page: str, index: int, code: str, tmp_path: Path) -> None:
    key = (page, index)
    if key in RUN_ELSEWHERE:
        pytest.skip(RUN_ELSEWHERE[key])
    script = SETUP.get(key, "") + code + CHECK.get(key, "")
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=600, check=False
    )
    assert result.returncode == 0, f"docs/{page} example {index} failed:\n{result.stderr[-3000:]}"
