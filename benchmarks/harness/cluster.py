"""The runs as Ray tasks on a cluster (``run --ray ADDRESS``)."""

from __future__ import annotations

import hashlib
import os
import shutil
import socket
from pathlib import Path
from typing import Any

from harness.records import run_name, write_run
from harness.run import done_message, train_run


def ray_node_dir(out: str) -> Path:
    """Where a Ray task keeps its run's checkpoints on the node that runs it (``SB3_SPEQ_RAY_DIR`` or ~/.cache)."""
    root = Path(os.environ.get("SB3_SPEQ_RAY_DIR") or Path.home() / ".cache" / "sb3-speq" / "ray")
    return root / f"{Path(out).name}-{hashlib.sha1(str(Path(out).resolve()).encode()).hexdigest()[:8]}"


def connect_ray(ray: Any, address: str, timeout: float = 10.0) -> None:
    """
    ``ray.init`` at ``address``, or one line naming it and why within about ``timeout`` seconds: a host:port
    (``ray://`` too) where nothing answers is found with a plain TCP connect first (Ray would retry for minutes).
    """
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if sep and port.isdigit():
        try:
            socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
        except OSError as error:
            raise SystemExit(f"--ray {address}: no Ray cluster answers there ({error})") from None
    try:
        ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise SystemExit(f"--ray {address}: no Ray cluster to connect to ({first})") from None


def run_on_ray(jobs: list[tuple[str, str, int]], args: dict) -> int:
    """
    Each run that is not done as one Ray task with ``num_cpus`` = ``--threads`` on the cluster at ``--ray``; its
    rows come back here and are written into ``--out``. A task that fails, or whose node dies, is retried
    (``--ray-retries``) and this says so. Returns the number of runs that failed every attempt.
    """
    try:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    except ImportError:
        raise SystemExit("--ray needs Ray on this machine and every node: pip install 'sb3-speq[ray]'") from None
    import harness

    # the tasks' functions travel by value (as a script's do): a node needs sb3-speq, not this folder
    ray.cloudpickle.register_pickle_by_value(harness)
    out = Path(args["out"])
    todo = []
    for job in jobs:
        name = run_name(*job, args)
        if (out / "runs" / f"{name}.csv").exists():
            print(f"skip {name} (done)", flush=True)
        else:
            todo.append((name, job))
    if not todo:
        return 0
    connect_ray(ray, args["ray"])
    driver = ray.get_runtime_context().get_node_id()
    cpus = ray.cluster_resources().get("CPU", 0)
    print(
        f"Ray cluster at {args['ray']}: {len(ray.nodes())} nodes, {cpus:g} CPUs; this driver on node {driver[:12]}", flush=True
    )

    @ray.remote(num_cpus=0)
    class Tracker:
        """Where each attempt of each run started, as the tasks report it."""

        def __init__(self) -> None:
            self.events: list[tuple[str, str]] = []

        def started(self, name: str, node: str) -> None:
            self.events.append((name, node))

        def drain(self) -> list[tuple[str, str]]:
            events, self.events = self.events, []
            return events

    # on this driver's node: it lives as long as this driver, whichever other node dies
    here = NodeAffinitySchedulingStrategy(node_id=driver, soft=False)
    tracker = Tracker.options(scheduling_strategy=here).remote()  # type: ignore[attr-defined]

    @ray.remote(num_cpus=args["threads"], max_retries=args["ray_retries"], retry_exceptions=True)
    def task(name: str, job: tuple[str, str, int]) -> dict[str, Any]:
        node = ray.get_runtime_context().get_node_id()
        tracker.started.remote(name, node)  # not waited for: a task that waits gives its CPUs back meanwhile
        local = {**args, "out": str(ray_node_dir(args["out"]))}  # this node's checkpoints: resumed on this node
        result = train_run(*job, local)
        shutil.rmtree(Path(local["out"]) / "checkpoints" / name, ignore_errors=True)
        return {**result, "node": node}

    names = {task.remote(name, job): name for name, job in todo}
    attempts: dict[str, list[str]] = {}
    pending, failed = list(names), 0
    while pending:
        done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
        try:
            events = ray.get(tracker.drain.remote())
        except ray.exceptions.RayError as error:  # progress only: the runs go on without it
            print(f"(progress lines lost: {type(error).__name__})", flush=True)
            events = []
        for name, node in events:
            attempts.setdefault(name, []).append(node)
            if len(attempts[name]) == 1:
                print(f"start {name} on node {node[:12]}", flush=True)
            else:
                why = f"attempt {len(attempts[name])}: the last one failed or its node died"
                print(f"retry {name} on node {node[:12]} ({why})", flush=True)
        for ref in done:
            try:
                result = ray.get(ref)
            except ray.exceptions.RayError as error:
                failed += 1
                print(f"failed {names[ref]} after {len(attempts.get(names[ref], []))} attempt(s): {error}", flush=True)
                continue
            write_run(out, result)
            print(f"{done_message(result)} on node {result['node'][:12]}", flush=True)
    return failed
