"""Where jobs run (nrc_data.run.executor): local processes or a Ray cluster give the same bytes,
the same one-line errors and the same progress; Ray retries a task whose worker dies, Ctrl-C
stops the cluster's tasks, a killed driver resumes, and a node that cannot see the output is
refused. The Ray tests run on one local Ray of 2 CPUs for the session (conftest.ray_cluster)."""

import _thread
import functools
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import resign_shard, tiny_config, tree_bytes
from executor_jobs import blind, dies_once_mid_scene, exit_at_once, refuse_three, sleep_recording_pid, square
from test_collect import ARGS
from test_shard import TINY_ARGS

import nrc_data.sources.collect
from cli.data import main
from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.run.errors import DatasetError
from nrc_data.run.executor import ExecutorConfig, ExecutorError, open_executor
from nrc_data.sources.collect import collect

ROOT = Path(__file__).resolve().parents[1]
LOCAL = [ExecutorConfig(), ExecutorConfig(workers=2)]
RAY = ExecutorConfig(kind="ray")


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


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


def test_a_task_error_is_the_same_one_line_error_as_local(tiny_dataset, ray_cluster, tmp_path):
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    rows = [r for r in pq.read_table(data / "frames.parquet").to_pylist() if r["scene"] == 1]
    tar = data / rows[0]["shard"]
    raw = bytearray(tar.read_bytes())
    for r in rows:  # every depth map of scene 1 zeroed: its co-visibility job fails
        raw[r["depth_offset"]:r["depth_offset"] + r["depth_size"]] = bytes(r["depth_size"])
    tar.write_bytes(bytes(raw))
    resign_shard(data, rows[0]["shard"])  # past shard's frame check: the measure job meets it
    outputs = []
    for args in (["--executor", "local"], ["--executor", "local", "--workers", 2], ["--executor", "ray"]):
        result = cli("shard", data, "--out", tmp_path / f"p{len(outputs)}", *TINY_ARGS, *args, "--no-progress")
        assert result.exit_code == 2
        outputs.append(result.output)
    assert outputs[0] == outputs[1] == outputs[2] and len(outputs[0].strip().splitlines()) == 1
    assert f"{tar}: frame s000001_v" in outputs[0] and "bad depth" in outputs[0]


def test_a_local_worker_that_dies_ends_the_run_in_one_line(tmp_path):
    with pytest.raises(ExecutorError) as e:
        with open_executor(ExecutorConfig(workers=2), tmp_path / "out") as run:
            run.map(exit_at_once, ((i,) for i in range(4)), lambda r: None)
    assert "a worker process died" in str(e.value) and "run the same command to resume" in str(e.value)
    assert "\n" not in str(e.value)


# --- Ray: same bytes, same progress ------------------------------------------------------------

def test_collect_on_ray_writes_the_bytes_of_one_local_process(tiny_dataset, ray_cluster, tmp_path):
    result = cli("collect", "--out", tmp_path / "r", *ARGS, "--executor", "ray", "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(tmp_path / "r") == tree_bytes(tiny_dataset)  # every shard, the index, the manifest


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
    from test_thor import FakeController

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
        deadline = time.time() + 60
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
    _wait_until(lambda: not any(_alive(pid) for pid in pids), 20)  # the running jobs' workers were stopped
    time.sleep(1.0)
    assert len(list(tmp_path.glob("started-*"))) == len(pids)  # and the waiting ones never started
    assert not list(tmp_path.glob("finished-*"))


def _wait_until(condition, seconds: float) -> None:
    deadline = time.time() + seconds
    while not condition() and time.time() < deadline:
        time.sleep(0.1)
    assert condition()


def _children(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        with open(f"/proc/{pid}/stat") as f:  # a zombie is dead
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (ProcessLookupError, FileNotFoundError):  # gone, also between the two looks
        return False


@pytest.mark.parametrize("how", [["--workers", "2"], ["--executor", "ray"]], ids=["local-2", "ray"])
def test_a_killed_driver_resumes_with_the_same_command_to_the_same_bytes(tmp_path, how, request):
    scenes = 8  # enough that the kill lands mid-run even on a slow, busy machine
    collect(tmp_path / "ref", tiny_config(scenes=scenes))
    if "ray" in how:
        how = [*how, "--ray-address", request.getfixturevalue("ray_cluster")]
    out = tmp_path / "d"
    args = ["--scenes", str(scenes), *ARGS[2:]]
    cmd = [sys.executable, "-c", "from cli.data import main; main()", "collect", "--out", str(out), *args, *how,
           "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, env=env)
    deadline = time.time() + 90
    while not list((out / "frames").glob("frames-*.tar")) and time.time() < deadline:
        time.sleep(0.005)
    children = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    if "ray" not in how:
        assert children  # the worker processes, which must not outlive their run
        _wait_until(lambda: not any(_alive(pid) for pid in children), 20)
    assert not (out / "manifest.json").exists()
    assert 1 <= len(list((out / "frames").glob("frames-*.tar"))) < scenes
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr
    assert tree_bytes(out) == tree_bytes(tmp_path / "ref")


# --- Ray: the shared-storage check, and Ray missing -------------------------------------------

@pytest.mark.parametrize("hidden", ["out", "data"])
def test_a_node_that_cannot_see_the_output_or_the_input_is_refused_by_name(tiny_dataset, ray_cluster, tmp_path,
                                                                          hidden):
    import ray

    node = ray.nodes()[0]
    out = tmp_path / "out"
    with pytest.raises(ExecutorError) as e:
        with open_executor(RAY, out, inputs=[tiny_dataset], node_probe=blind(str(out) if hidden == "out" else
                                                                             str(tiny_dataset))):
            pass
    message = str(e.value)
    assert message.startswith(f"{out if hidden == 'out' else tiny_dataset}: not visible from Ray node ")
    assert node["NodeManagerHostname"] in message and node["NodeManagerAddress"] in message
    assert "\n" not in message and "shared filesystem" in message
    assert list(out.iterdir()) == []  # the probe file is gone
    with open_executor(RAY, out, inputs=[tiny_dataset]):  # the node does see them, so the real probe passes
        pass


def test_without_ray_the_ray_executor_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    result = cli("collect", "--out", tmp_path / "d", *ARGS, "--executor", "ray", "--no-progress")
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert "pip install 'nrc[ray]'" in result.output


def test_an_address_where_no_cluster_answers_is_a_one_line_error_at_once(tmp_path):
    pytest.importorskip("ray")
    cmd = [sys.executable, "-c", "from cli.data import main; main()", "collect", "--out", str(tmp_path / "d"), *ARGS,
           "--executor", "ray", "--ray-address", "127.0.0.1:1", "--no-progress"]
    result = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                            timeout=60)  # ray.init alone would retry for minutes
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert "--ray-address 127.0.0.1:1: no Ray cluster answers there" in result.stderr


@pytest.mark.parametrize("args,message", [
    (["--workers", "2", "--executor", "ray"], "--workers is for --executor local"),
    (["--ray-address", "10.0.0.1:6379"], "--ray-address needs --executor ray"),
    (["--workers", "0"], "--workers must be at least 1"),
])
def test_executor_options_that_do_not_fit_are_refused_in_one_line(tmp_path, args, message):
    result = cli("collect", "--out", tmp_path / "d", *ARGS, *args, "--no-progress")
    assert result.exit_code == 2 and message in result.output and len(result.output.strip().splitlines()) == 1
