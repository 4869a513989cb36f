"""Where jobs run (nrc_data.run.executor): local processes or a Ray cluster give the same bytes,
the same errors and the same progress; Ray retries a task whose worker dies, Ctrl-C stops the
running jobs, a node that cannot see the output is refused, and a cluster given by address is
used as it is. The Ray tests run on one local Ray of 2 CPUs on 127.0.0.1 for the session
(conftest.ray_cluster). What a user sees of these through
nrc-data (options, a killed driver, one-line errors) is tested in tests/cli/test_data_collect.py
and test_data_shard.py."""

import _thread
import functools
import logging
import os
import signal
import socket
import threading
import time

import pytest
from conftest import FakeController, is_alive, tiny_config, tree_bytes, wait_until
from executor_jobs import blind, dies_once_mid_scene, exit_at_once, refuse_three, sleep_recording_pid, square

import nrc_data.sources.collect
from nrc_data.contract.manifest import MANIFEST
from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.run.errors import DatasetError
from nrc_data.run.executor import ExecutorConfig, ExecutorError, open_executor
from nrc_data.run.ray_head import LOOPBACK_ONLY
from nrc_data.sources.collect import collect

LOCAL = [ExecutorConfig(), ExecutorConfig(workers=2)]
RAY = ExecutorConfig(kind="ray")


@pytest.fixture(params=[*LOCAL, RAY], ids=["local", "local-2", "ray"])
def executor(request):
    if request.param.kind == "ray":
        request.getfixturevalue("ray_cluster")
    return request.param


# --- the seam on every executor ---------------------------------------------------------------

def test_every_job_runs_once_with_few_jobs_waiting(executor, tmp_path):
    made, results, waiting = [], [], []

    def jobs():
        for i in range(40):
            made.append(i)
            yield (i,)

    def on_result(r):
        results.append(r)
        waiting.append(len(made) - len(results))

    with open_executor(executor, tmp_path / "out") as run:
        run.map(square, jobs(), on_result)
    assert sorted(results) == [i * i for i in range(40)]
    assert max(waiting) <= 4  # two per slot: memory does not grow with the job count


def test_a_jobs_error_reaches_the_caller_as_itself(executor, tmp_path):
    with pytest.raises(DatasetError) as e:
        with open_executor(executor, tmp_path / "out") as run:
            run.map(refuse_three, ((i,) for i in range(8)), lambda r: None)
    assert type(e.value) is DatasetError and str(e.value) == "/data/frames-000003.tar: frame 7: bad record"


def test_a_local_worker_that_dies_ends_the_run_in_one_line(tmp_path):
    with pytest.raises(ExecutorError) as e:
        with open_executor(ExecutorConfig(workers=2), tmp_path / "out") as run:
            run.map(exit_at_once, ((i,) for i in range(4)), lambda r: None)
    assert "a worker process died" in str(e.value) and "run the same command to resume" in str(e.value)
    assert "\n" not in str(e.value)


# --- Ray: same bytes, same progress ------------------------------------------------------------


def test_shard_on_ray_writes_the_bytes_of_one_local_process_with_one_bar_per_step(tiny_dataset, ray_cluster,
                                                                                     tmp_path):
    cfg = ShardConfig(window=5, pairs_per_window=2, pairs_per_shard=10, seed=3,
                      split=(("train", 0.34), ("val", 0.33), ("test", 0.33)))
    reference = shard(tiny_dataset, tmp_path / "local", cfg)
    seen: dict[str, list] = {}
    manifest = shard(tiny_dataset, tmp_path / "ray", cfg, executor=RAY,
                     progress=lambda step, done, total: seen.setdefault(step, []).append((done, total)))
    assert tree_bytes(tmp_path / "ray") == tree_bytes(tmp_path / "local") and manifest == reference
    pairs = manifest["counts"]["pairs"]
    for step in ("measure", "write"):  # pairs done, from the tasks' results, over the whole job
        done = [d for d, _ in seen[step]]
        assert seen[step][0] == (0, pairs) and seen[step][-1] == (pairs, pairs) and done == sorted(done)
        assert len(seen[step]) > 2


def test_thor_ingest_on_ray_writes_the_bytes_of_one_local_process(ray_cluster, tmp_path):
    from nrc_data.sim.planner import PlannerConfig
    from nrc_data.sources.thor import collect_thor

    args = (["Fake0", "Fake1", "Fake2"], 2, 6, PlannerConfig())
    collect_thor(FakeController, tmp_path / "local", *args)
    progress = []
    collect_thor(FakeController, tmp_path / "ray", *args, executor=RAY, progress=lambda *p: progress.append(p))
    assert tree_bytes(tmp_path / "ray") == tree_bytes(tmp_path / "local")
    assert progress[0] == (0, 36) and progress[-1] == (36, 36)


# --- Ray: failures ---------------------------------------------------------------------------

def test_a_task_whose_worker_dies_is_retried_to_the_same_bytes(tiny_dataset, ray_cluster, tmp_path, monkeypatch):
    marker = tmp_path / "died"
    monkeypatch.setattr(nrc_data.sources.collect, "_collect_scene",
                        functools.partial(dies_once_mid_scene, str(marker), nrc_data.sources.collect._collect_scene))
    collect(tmp_path / "d", tiny_config(), executor=RAY)
    assert marker.exists()  # the worker did die, half way through scene 1
    assert tree_bytes(tmp_path / "d") == tree_bytes(tiny_dataset)


@pytest.mark.parametrize("executor", [ExecutorConfig(workers=2), RAY], ids=["local-2", "ray"])
def test_ctrl_c_stops_the_running_jobs_and_starts_no_more(executor, tmp_path, request):
    if executor.kind == "ray":
        request.getfixturevalue("ray_cluster")

    def interrupt_once_started():
        deadline = time.time() + 600  # against a hang only: a busy machine starts its workers late
        while len(list(tmp_path.glob("started-*"))) < 2 and time.time() < deadline:
            time.sleep(0.05)
        _thread.interrupt_main()

    # Ctrl-C as Python's default handler takes it, also where the runner inherited SIGINT
    # ignored (a job started in the background by a non-interactive shell).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    request.addfinalizer(lambda: signal.signal(signal.SIGINT, previous))
    threading.Thread(target=interrupt_once_started, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        with open_executor(executor, tmp_path / "out") as run:
            run.map(sleep_recording_pid, ((str(tmp_path), i) for i in range(6)), lambda r: None)
    pids = [int(p.read_text()) for p in tmp_path.glob("started-*")]
    assert len(pids) >= 2
    wait_until(lambda: not any(is_alive(pid) for pid in pids), 60)  # the running jobs' workers were stopped
    time.sleep(1.0)
    assert len(list(tmp_path.glob("started-*"))) == len(pids)  # and the waiting ones never started
    assert not list(tmp_path.glob("finished-*"))


# --- Ray: the shared-storage check, and Ray missing -------------------------------------------

@pytest.mark.parametrize("hidden", ["out", "data"])
def test_a_node_that_cannot_see_the_output_or_the_input_is_refused_by_name(tiny_dataset, ray_cluster, tmp_path,
                                                                          hidden):
    import ray

    node = ray.nodes()[0]
    out = tmp_path / "out"
    with pytest.raises(ExecutorError) as e:
        with open_executor(RAY, out, inputs=[tiny_dataset / MANIFEST], node_probe=blind(str(out) if hidden == "out" else
                                                                             str(tiny_dataset))):
            pass
    message = str(e.value)
    assert message.startswith(f"{out if hidden == 'out' else tiny_dataset}: not visible from Ray node ")
    assert node["NodeManagerHostname"] in message and node["NodeManagerAddress"] in message
    assert "\n" not in message and "shared filesystem" in message
    assert list(out.iterdir()) == []  # the probe file is gone
    with open_executor(RAY, out, inputs=[tiny_dataset / MANIFEST]):  # the node does see them, so the real probe passes
        pass


# --- Ray: a cluster given by address ------------------------------------------------------------

@pytest.mark.parametrize("given", ["ray_address", "RAY_ADDRESS"])
def test_a_given_cluster_is_used_as_it_is_without_the_local_rays_loopback_mode(tmp_path, monkeypatch, given):
    ray = pytest.importorskip("ray")
    from ray._private import ray_constants

    import nrc_data.run.ray_head

    def init(**kwargs):  # what a real cluster would be connected with
        seen.append((kwargs, ray_constants.ENABLE_RAY_CLUSTER, {name: os.environ.get(name) for name in LOOPBACK_ONLY}))
        raise ConnectionError("no cluster in this test")

    seen = []
    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # a run of its own, even beside the session's Ray
    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", True)  # Ray's cluster mode, as Linux has it
    monkeypatch.setattr(nrc_data.run.ray_head, "local_ray", lambda *args: pytest.fail("started a local Ray"))
    with socket.create_server(("127.0.0.1", 0)) as server:  # a port that answers, as a head's would
        address = f"127.0.0.1:{server.getsockname()[1]}"
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
        if given == "RAY_ADDRESS":
            monkeypatch.setenv("RAY_ADDRESS", address)
        cfg = ExecutorConfig(kind="ray", ray_address=address if given == "ray_address" else None)
        with pytest.raises(ExecutorError, match="cannot connect to a Ray cluster"):
            with open_executor(cfg, tmp_path / "out"):
                pass
    # Ray's own handling of the address (it swaps 127.0.0.1 for the interface's on Linux), not the local Ray's.
    assert seen == [({"address": address, "logging_level": logging.WARNING, "log_to_driver": False}, True,
                     {name: None for name in LOOPBACK_ONLY})]
