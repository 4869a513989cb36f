"""Where a stage's jobs run: here, in local worker processes, or as tasks on a Ray cluster.

A stage (collect, shard's measure and write steps, the THOR ingest) cuts its work into jobs
that each write one file atomically and return a small result (a shard's manifest entry, a
count), and hands them with the job function to ``Executor.map``. The stage does not know where
its jobs run: what a job writes depends on its arguments alone, so every executor writes the
same bytes, and a job lost anywhere (a killed run, a dead worker) leaves no partial output and
is redone by a retry or by the next run.

- ``local`` (the default): ``workers`` = 1 runs the jobs in this process, more in that many
  spawned processes. A worker process that dies ends the run in one line (run it again to
  resume); Ctrl-C stops the workers.
- ``ray``: one task per job on a Ray cluster (``ray_address``, else ``RAY_ADDRESS``, else a
  local Ray started for the run, on 127.0.0.1 only, which ends with the run's process however it
  ends: see ray_head.py). A task whose worker process or node dies is retried
  (``max_retries``); Ctrl-C cancels the outstanding tasks (after a job's error they end on
  their own, see ``RayExecutor.map``). At the start a
  task on every node that can run the jobs checks that it sees the output directory and the
  inputs as the driver does, so that no node writes shards where the driver never finds them.

In both, jobs are made lazily and at most two per slot (a worker process, or a task's worth of
the cluster's CPUs and GPUs) wait at a time, so memory does not grow with the job count; a
job's error reaches the caller as the job's own exception (a DatasetError stays one line).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import math
import multiprocessing as mp
import os
import secrets
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Protocol, Sequence

from .errors import ConfigError
from .fileio import sha256_file, write_bytes_atomic
from .typed import check_range, check_ranges

EXECUTORS = ("local", "ray")
RAY_MISSING = "`executor` ray needs Ray: pip install 'nrc[ray]'"
MAX_WORKERS = 1024  # local worker processes: more is a typo (and past a C int, a process pool's OverflowError)
PROBE_NAME = ".nrc-probe"  # in the output directory while the nodes check that they see it
PROBE_TIMEOUT_S = 120.0
CONNECT_TIMEOUT_S = 10.0
RESUME = "finished shards are kept: run the same command to resume"

Job = tuple  # the arguments of one call of the job function
OnResult = Callable[[Any], None]


class ExecutorError(RuntimeError):
    """A run that cannot go on for a reason outside its data (a worker or node lost for good, a
    Ray cluster that cannot run it); the message says what to do."""


@dataclass(frozen=True)
class ExecutorConfig:
    kind: str = "local"
    """local: this machine's processes; ray: one task per job on a Ray cluster"""
    workers: int = 1
    """local: processes running the jobs (1: this process); the output does not depend on it

    in [1, MAX_WORKERS]"""
    ray_address: str | None = None
    """ray: the cluster to use, as given; None: the RAY_ADDRESS environment variable, else a local
    Ray started for the run, on 127.0.0.1 only"""
    gpus_per_task: float = 0.0
    """ray: GPUs each task reserves (AI2-THOR renders on one; 0.25 runs four per GPU)

    in [0, inf)"""
    max_retries: int = 3
    """ray: reruns of a task whose worker process or node died (never of a job's own error)

    in [0, inf)"""

    def __post_init__(self):
        if self.kind not in EXECUTORS:
            raise ValueError(f"`executor` must be one of {', '.join(EXECUTORS)}, got {self.kind!r}")
        check_ranges(self)  # the ranges the docstrings state; below, what a range cannot say
        if self.kind == "local":
            if self.ray_address is not None:
                raise ValueError("`ray_address` needs `executor` ray")
            if self.gpus_per_task:
                raise ValueError("`ray_gpus_per_task` needs `executor` ray")
        elif self.workers != 1:
            raise ValueError("`workers` is for `executor` local; a Ray run uses the cluster's CPUs (and GPUs)")


class Executor(Protocol):
    def map(self, fn: Callable[..., Any], jobs: Iterable[Job], on_result: OnResult) -> None:
        """Run ``fn(*job)`` for every job; call ``on_result(result)`` here as each job ends
        (in any order). A job's error is raised here, and the jobs still running are stopped."""


def tally(report: Callable[[int, int], None], total: int) -> Callable[[int], None]:
    """Progress over job results: reports (0, total) now, then ``add(n)`` reports (done + n, total)."""
    done = 0
    report(0, total)

    def add(n: int) -> None:
        nonlocal done
        done += n
        report(done, total)

    return add


@contextlib.contextmanager
def open_executor(cfg: ExecutorConfig, out: Path, inputs: Sequence[Path] = (),
                  node_probe: Callable[[dict[str, str]], list[str]] | None = None) -> Iterator[Executor]:
    """The executor ``cfg`` names, for a run that writes the directory ``out`` and reads the
    files ``inputs`` (its input datasets' manifests) and what lies beside them. A Ray run first
    checks that every node sees them (``node_probe``: what the check runs on each node,
    ``read_on_node``), and at the end disconnects from the cluster, or stops the Ray it started."""
    if cfg.kind == "local":
        yield LocalExecutor(cfg.workers)
        return
    with _ray_session(cfg) as ray:
        nodes = _task_nodes(ray, cfg)
        check_shared_storage(ray, nodes, Path(out), [Path(p) for p in inputs], node_probe or read_on_node)
        yield RayExecutor(ray, cfg, slots=sum(_slots(n["Resources"], cfg) for n in nodes))


# --- local ---------------------------------------------------------------------------------------

def check_workers(workers: int, low: int = 1) -> None:
    """ConfigError unless ``workers`` (local processes: a function's parameter, where
    ExecutorConfig's field states its range) is in [low, MAX_WORKERS]."""
    check_range("workers", workers, low, MAX_WORKERS)


class LocalExecutor:
    def __init__(self, workers: int = 1):
        self.workers = workers

    def map(self, fn: Callable[..., Any], jobs: Iterable[Job], on_result: OnResult) -> None:
        if self.workers == 1:
            for job in jobs:
                result = fn(*job)
                del job  # before the next job is made: one job's arguments in memory at a time
                on_result(result)
            return
        # spawn: no fork of this process's threads (a progress bar's) or state
        pool = cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent)
        pending: set = set()
        try:
            for job in jobs:
                pending.add(pool.submit(fn, *job))
                if len(pending) >= 2 * self.workers:
                    pending = _finish_local(pending, on_result)
            while pending:
                pending = _finish_local(pending, on_result)
        except BaseException:
            _stop_pool(pool)
            raise
        pool.shutdown()


def _exit_with_parent() -> None:
    """In a worker: end when the run's process ends, however it ends (SIGKILL included), so that
    no orphan goes on writing beside the run that resumes it."""
    parent = mp.parent_process()
    threading.Thread(target=lambda: (parent.join(), os._exit(1)), daemon=True).start()


def _finish_local(pending: set, on_result: OnResult) -> set:
    done: set = set()
    while not done:  # a timeout, so that Ctrl-C is seen within a second
        done, pending = cf.wait(pending, timeout=1.0, return_when=cf.FIRST_COMPLETED)
    for future in done:
        try:
            result = future.result()  # re-raises the job's own error
        except cf.process.BrokenProcessPool:
            raise ExecutorError(f"a worker process died (killed, or out of memory?); {RESUME}") from None
        on_result(result)
    return pending


def _stop_pool(pool: cf.ProcessPoolExecutor) -> None:
    """Stop the workers now, running jobs included (their temporary files are left for the next
    run to remove). ProcessPoolExecutor has no public way to do this before Python 3.14."""
    processes = list((pool._processes or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()


# --- Ray -------------------------------------------------------------------------------------------

@contextlib.contextmanager
def _ray_session(cfg: ExecutorConfig):
    try:
        import ray
    except ImportError:
        raise ValueError(RAY_MISSING) from None
    if ray.is_initialized():  # the caller's own connection (a notebook, the test suite): kept
        yield ray
        return
    address = cfg.ray_address or os.environ.get("RAY_ADDRESS")
    with contextlib.nullcontext(address) if address else _started_ray() as address:
        _check_reachable(address)
        try:
            # Workers' output stays in the cluster's logs: the command's own output is its progress
            # bar and its one-line errors.
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise ExecutorError(f"`ray_address` {address}: cannot connect to a Ray cluster ({_first_line(e)})") from None
        try:
            yield ray
        finally:
            ray.shutdown()


@contextlib.contextmanager
def _started_ray():
    """The address of a local Ray started for this run, which ends with it (ray_head.py)."""
    from .ray_head import HeadFailed, local_ray

    try:
        with local_ray() as address:
            yield address
    except HeadFailed as e:
        raise ExecutorError(f"{e}; or give a running cluster with `ray_address`") from None


def _check_reachable(address: str) -> None:
    """ExecutorError at once if ``address`` (host:port, or ray://host:port) does not answer:
    ray.init would retry it for minutes."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return  # "local", "auto": Ray's own look-up
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise ExecutorError(f"`ray_address` {address}: no Ray cluster answers there ({e.strerror or e}); start one "
                            "with `ray start --head`, or check the address") from None


def _slots(resources: dict, cfg: ExecutorConfig) -> int:
    """How many tasks (one CPU, ``gpus_per_task`` GPUs each) a node's resources hold at once."""
    slots = int(resources.get("CPU", 0))
    if cfg.gpus_per_task:
        slots = min(slots, math.floor(resources.get("GPU", 0) / cfg.gpus_per_task + 1e-9))
    return slots


def _task_nodes(ray, cfg: ExecutorConfig) -> list[dict]:
    """The alive nodes that can run a task."""
    nodes = [n for n in ray.nodes() if n["Alive"] and _slots(n["Resources"], cfg) > 0]
    if not nodes:
        need = f"1 CPU and {cfg.gpus_per_task:g} GPU" if cfg.gpus_per_task else "1 CPU"
        raise ExecutorError(f"no node of the Ray cluster has {need} free for a task (resources: "
                            f"{ray.cluster_resources()}); add nodes or lower `ray_gpus_per_task`")
    return nodes


def read_on_node(expected: dict[str, str]) -> list[str]:
    """On a node: the paths of ``expected`` (path -> sha256 on the driver) it cannot read with
    the driver's bytes."""
    unseen = []
    for path, sha in expected.items():
        try:
            ok = sha256_file(Path(path)) == sha
        except OSError:
            ok = False
        if not ok:
            unseen.append(path)
    return unseen


def check_shared_storage(ray, nodes: list[dict], out: Path, inputs: list[Path],
                         node_probe: Callable[[dict[str, str]], list[str]]) -> None:
    """Refuse the run, naming the node (and the folder it cannot see), unless a task on each of
    ``nodes`` reads the probe file the driver writes into ``out`` (a random token) and the files
    ``inputs`` (the input datasets' manifests) as the driver does."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    out.mkdir(parents=True, exist_ok=True)
    probe = out / PROBE_NAME
    write_bytes_atomic(probe, secrets.token_hex(16).encode())
    try:
        where = {str(probe): out, **{str(p): p.parent for p in inputs}}
        expected = {path: sha256_file(Path(path)) for path in where}
        task = ray.remote(node_probe)
        refs = {task.options(num_cpus=0, max_retries=0,
                             scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
                             ).remote(expected): n for n in nodes}
        ready, late = ray.wait(list(refs), num_returns=len(refs), timeout=PROBE_TIMEOUT_S)
        if late:
            for ref in late:
                ray.cancel(ref, force=True)
            raise ExecutorError(f"{out}: Ray node {_node_name(refs[late[0]])} did not answer the shared-storage "
                                f"check within {PROBE_TIMEOUT_S:.0f} s")
        for ref in ready:
            unseen = ray.get(ref)
            if unseen:
                raise ExecutorError(f"{where[unseen[0]]}: not visible from Ray node {_node_name(refs[ref])}; the "
                                    "output and input directories must be on storage every node mounts at the "
                                    "same path (a shared filesystem)")
    finally:
        probe.unlink(missing_ok=True)


def _node_name(node: dict) -> str:
    return f"{node['NodeManagerHostname']} ({node['NodeManagerAddress']})"


def _call(fn: Callable[..., Any], *job) -> Any:
    return fn(*job)


class RayExecutor:
    def __init__(self, ray, cfg: ExecutorConfig, slots: int):
        self.ray, self.cfg, self.window = ray, cfg, 2 * max(1, slots)
        self.task = ray.remote(_call).options(num_cpus=1, num_gpus=cfg.gpus_per_task, max_retries=cfg.max_retries,
                                               retry_exceptions=False)

    def map(self, fn: Callable[..., Any], jobs: Iterable[Job], on_result: OnResult) -> None:
        pending: list = []
        try:
            for job in jobs:
                pending.append(self.task.remote(fn, *job))
                if len(pending) >= self.window:
                    pending = self._finish_one(pending, on_result)
            while pending:
                pending = self._finish_one(pending, on_result)
        except BaseException as e:
            # Ctrl-C: the cluster's outstanding tasks stop. A job's error leaves them to end on
            # their own (each writes its file atomically; the next run keeps or redoes it): a
            # cancel that races a task's completion can abort the driver inside Ray ("Tried to
            # complete task that was not pending", Ray 2.61), which would hide the error.
            if isinstance(e, KeyboardInterrupt) and pending:
                _, running = self.ray.wait(pending, num_returns=len(pending), timeout=0)
                for ref in running:  # not those already done: the narrower that race
                    self.ray.cancel(ref, force=True)
            raise

    def _finish_one(self, pending: list, on_result: OnResult) -> list:
        ready: list = []
        while not ready:  # a timeout, so that Ctrl-C is seen within a second
            ready, pending = self.ray.wait(pending, num_returns=1, timeout=1.0)
        on_result(self._result(ready[0]))
        return pending

    def _result(self, ref) -> Any:
        exceptions = self.ray.exceptions
        try:
            return self.ray.get(ref)
        except exceptions.RayTaskError as e:  # the job's own error: raised here as itself
            if isinstance(e.cause, Exception):
                raise e.cause from None
            raise ExecutorError(f"a Ray task failed: {_first_line(e)}") from None
        except exceptions.RayError as e:  # a worker or node lost beyond the retries, an object lost
            raise ExecutorError(f"a Ray task was lost ({type(e).__name__}, after {self.cfg.max_retries} retries); "
                                f"{RESUME}") from None


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]
