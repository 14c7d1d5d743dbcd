"""
The results pages include the tables that ``reproduce.py report`` (and, for the minutes, ``end_to_end.py``) writes,
and those tables are what it writes now.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MINUTES = ["--minutes", "benchmarks/results/minutes_100k/minutes.json"]
#: each results folder's report command, as its page gives it
REPORTS = {
    "four_envs_100k": [*MINUTES, "--anchors", "benchmarks/anchors/simbav2_archive_v4_300k.csv"],
    "hopper_100k": MINUTES,
    "walker2d_100k": MINUTES,
    "ant_diagnosis_100k": MINUTES,
    "ant_nocfrc_100k": [],
    "idp_30k": [],
    "mask_fix_100k": MINUTES,
}


def included() -> set[Path]:
    """The files the docs pages include with ``--8<--``."""
    pages = [*ROOT.glob("docs/*.md"), *ROOT.glob("docs/results/*.md")]
    return {ROOT / name for page in pages for name in re.findall(r'^--8<-- "([^"]+)"', page.read_text(), flags=re.M)}


#: the minutes measured alike: the tables ``end_to_end.py`` writes beside its ``minutes.json``
MINUTES_DIR = ROOT / "benchmarks" / "results" / "minutes_100k"
MINUTES_TABLES = {MINUTES_DIR / "summary.md", MINUTES_DIR / "minutes.md"}


def report_tables() -> set[Path]:
    return included() - MINUTES_TABLES


def test_every_included_table_is_a_report_table() -> None:
    files = report_tables()
    assert len(files) >= 6
    for path in files:
        assert path.is_file(), path
        folder = path.relative_to(ROOT / "benchmarks" / "results").parts[0]
        assert folder in REPORTS and path.parent.name == "tables", path


def test_the_included_minutes_are_what_end_to_end_writes_from_its_measurement(tmp_path: Path) -> None:
    assert included() >= MINUTES_TABLES
    source = MINUTES_DIR / "minutes.json"
    command = [sys.executable, "benchmarks/end_to_end.py", "--tables-from", str(source), "--out", str(tmp_path)]
    subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300, check=True)
    for path in MINUTES_TABLES:
        assert (tmp_path / path.name).read_text() == path.read_text(), path.name


@pytest.mark.parametrize("folder", sorted({p.relative_to(ROOT / "benchmarks" / "results").parts[0] for p in report_tables()}))
def test_included_tables_match_a_fresh_report(folder: str, tmp_path: Path) -> None:
    committed = ROOT / "benchmarks" / "results" / folder
    fresh = tmp_path / folder
    shutil.copytree(committed, fresh, ignore=shutil.ignore_patterns("figures", "tables", "table1.md", "summary.json"))
    command = [sys.executable, "benchmarks/reproduce.py", "report", "--out", str(fresh), *REPORTS[folder]]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    names = sorted(p.name for p in (committed / "tables").glob("*.md"))
    assert names == sorted(p.name for p in (fresh / "tables").glob("*.md"))
    for name in names:
        assert (fresh / "tables" / name).read_text() == (committed / "tables" / name).read_text(), name
    assert (fresh / "table1.md").read_text() == (committed / "table1.md").read_text()
