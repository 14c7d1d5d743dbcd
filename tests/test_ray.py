"""
``reproduce.py run --ray``: a real two-node Ray cluster on this machine (a head and a worker node, each a
raylet process of its own with 1 CPU), six tiny runs on it (SAC, CrossQ and SPEQ, two seeds), then the
worker node killed mid-run.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray", reason="the ray extra: pip install -e '.[ray]'")
from ray.cluster_utils import Cluster  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RUN = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "run", "--envs", "Pendulum-v1", "--threads", "1"]
# 50 random steps, a phase of 750 updates at 100 env steps, an evaluation of 1 episode every 10; 32-unit
# networks (the variant "+small"): the cluster's plumbing is under test, not the paper's networks
TINY = [
    "--seeds",
    "0",
    "1",
    "--systems",
    "sac",
    "crossq_small",
    "speq",
    "--steps",
    "120",
    "--scale",
    "0.01",
    "--eval-episodes",
    "1",
    "--set",
    "policy_kwargs=dict(net_arch=[32])",
    "--tag",
    "small",
]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    # the nodes' workers inherit this: their checkpoints go to a throwaway folder, not ~/.cache
    saved = os.environ.get("SB3_SPEQ_RAY_DIR")
    os.environ["SB3_SPEQ_RAY_DIR"] = str(tmp_path_factory.mktemp("nodes"))
    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    nodes.add_node(num_cpus=1)
    nodes.wait_for_nodes()
    yield nodes
    nodes.shutdown()
    if saved is None:
        os.environ.pop("SB3_SPEQ_RAY_DIR")
    else:
        os.environ["SB3_SPEQ_RAY_DIR"] = saved


def environment() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def table(path: Path, skip: set[str]) -> list[dict[str, str]]:
    with path.open() as f:
        return [{k: v for k, v in row.items() if k not in skip} for row in csv.DictReader(f)]


def test_six_runs_on_two_nodes_equal_the_runs_without_ray(cluster: Any, tmp_path: Path) -> None:
    ray_out, local_out = tmp_path / "ray", tmp_path / "local"
    result = subprocess.run(
        [*RUN, *TINY, "--out", str(ray_out), "--ray", cluster.address],
        env=environment(),
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    # one progress line per finished run, naming the node that ran it: both nodes ran tasks
    done = re.findall(r"^done (\S+): return \S+ after 120 steps in \S+ s on node (\w+)$", result.stdout, re.M)
    assert len(done) == 6, result.stdout
    nodes = {node.node_id[:12] for node in [cluster.head_node, *cluster.worker_nodes]}
    assert {node for _, node in done} == nodes, result.stdout

    local = subprocess.run([*RUN, *TINY, "--out", str(local_out)], capture_output=True, text=True, timeout=900, check=False)
    assert local.returncode == 0, local.stderr[-3000:]
    for name, _ in done:
        # the same seeds and one thread give the same rows; only the wall clocks differ
        assert table(ray_out / "runs" / f"{name}.csv", {"wall_seconds"}) == table(
            local_out / "runs" / f"{name}.csv", {"wall_seconds"}
        ), name
        if name.startswith("speq+"):
            skip = {"seconds", "val_seconds"}
            assert table(ray_out / "phases" / f"{name}.csv", skip) == table(local_out / "phases" / f"{name}.csv", skip)
    report = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "report", "--out", str(ray_out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert report.returncode == 0 and "| speq+small | Pendulum-v1 | 2 | 1.0 |" in report.stdout, report.stderr[-2000:]
    # everything is done: a second run skips all six without starting Ray
    again = subprocess.run(
        [*RUN, *TINY, "--out", str(ray_out), "--ray", cluster.address],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert again.stdout.count("(done)") == 6 and "Ray cluster" not in again.stdout


@pytest.mark.slow  # about a minute; the default run keeps the six-run test of the same cluster
def test_a_run_whose_node_dies_is_retried_on_the_other_node(cluster: Any, tmp_path: Path) -> None:
    # runs long enough to be killed in their middle: 600 env steps, an evaluation every 20
    settings = ["--seeds", "0", "1", "--systems", "sac", "--steps", "600", "--scale", "0.02", "--eval-episodes", "1"]
    out = tmp_path / "out"
    command = [*RUN, *settings, "--out", str(out), "--ray", cluster.address]
    driver = subprocess.Popen(command, env=environment(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert driver.stdout is not None
    lines: list[str] = []
    (worker,) = cluster.worker_nodes
    victim = None
    deadline = time.monotonic() + 600
    while victim is None and time.monotonic() < deadline:
        line = driver.stdout.readline()
        if not line:
            break
        lines.append(line)
        started = re.match(rf"start (\S+) on node {worker.node_id[:12]}$", line.strip())
        if started:
            victim = started.group(1)
    assert victim is not None, "".join(lines)
    assert f"this driver on node {cluster.head_node.node_id[:12]}" in "".join(lines)
    time.sleep(3)  # into the run
    cluster.remove_node(worker, allow_graceful=False)
    rest, _ = driver.communicate(timeout=900)
    output = "".join(lines) + rest
    # the driver's own lines (Ray adds the dead node's logs to its output)
    progress = "\n".join(line for line in output.splitlines() if not line.startswith(("[", " ", "\t")))
    assert driver.returncode == 0, progress[-5000:]
    assert f"retry {victim} on node {cluster.head_node.node_id[:12]}" in output, progress[-5000:]
    assert re.search(rf"^done {victim}: return \S+ after 600 steps", output, re.M), progress[-5000:]
    # complete, once: every evaluation of the schedule, none twice (and the final model's, after the last update)
    rows = table(out / "runs" / f"{victim}.csv", set())
    assert [int(r["env_steps"]) for r in rows] == [*range(20, 620, 20), 600], [r["env_steps"] for r in rows]


@pytest.mark.parametrize("address", ["127.0.0.1:1", "ray://127.0.0.1:1"])
def test_an_address_where_no_cluster_answers_fails_in_one_line(address: str, tmp_path: Path) -> None:
    command = [*RUN, "--systems", "sac", "--steps", "200", "--seeds", "0", "--ray", address, "--out", str(tmp_path)]
    started = time.monotonic()
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode != 0 and time.monotonic() - started < 60
    assert result.stderr.strip().splitlines()[-1].startswith(f"--ray {address}: no Ray cluster answers there")
