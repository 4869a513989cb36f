"""nrc-data collect as a user runs it: bytes that do not depend on workers or executor, one-line
errors for bad arguments and executor options, resume after a kill, one run at a time on an
output directory."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from click.testing import CliRunner
from conftest import (COLLECT_ARGS, ROOT, child_pids, descendants, inet_sockets, is_alive, refused_while_another_runs,
                      start_paused_run, tiny_config, tree_bytes, wait_until)

from cli.data import main
from nrc_data.run.ray_head import LOOPBACK_ONLY
from nrc_data.sources.collect import collect


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_output_bytes_do_not_depend_on_workers(tiny_dataset, tmp_path):
    result = run("collect", "--out", tmp_path / "w2", *COLLECT_ARGS, "--workers", 2, "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(tmp_path / "w2") == tree_bytes(tiny_dataset)


@pytest.mark.parametrize("args,message", [
    (["--actions", "0"], "--actions must be at least 1"),
    (["--scenes", "0"], "--scenes must be at least 1"),
    (["--videos-per-scene", "101"], "at most 100"),
    (["--fov", "200"], "field of view"),
    (["--resolution", "100000"], "at most 4096"),
    (["--scene-range", "2:9"], "--scene-range"),
    (["--scene-range", "a:b"], "--scene-range"),
    (["--workers", "0"], "--workers"),
    (["--scenes", str(10**20)], "--scenes must be at most 1000000"),  # hung building its scene list
    (["--seed", "-1"], "--seed must be at least 0"),
    (["--fields", "depth,inst"], "--fields must include rgb"),
    (["--fields", "rgb,colour"], "--fields: 'colour' is not rendered (choose from rgb, depth, inst"),
])
def test_bad_arguments_get_one_line_and_a_nonzero_exit(tmp_path, args, message):
    result = run("collect", "--out", tmp_path / "d", "--scenes", 3, "--actions", 5, *args)
    assert result.exit_code == 2
    assert message in result.output and len(result.output.strip().splitlines()) == 1


def test_an_out_holding_another_dataset_is_refused(tiny_dataset, tiny_pairs, tmp_path):
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    result = run("collect", "--out", root, *COLLECT_ARGS[:-2], "--resolution", 64)
    assert result.exit_code == 2 and "other arguments" in result.output and "resolution" in result.output
    pairs = shutil.copytree(tiny_pairs, tmp_path / "p")
    result = run("collect", "--out", pairs, *COLLECT_ARGS, "--no-progress")  # was: "holds frames without generator.json"
    assert result.exit_code == 2 and result.output.strip() == \
        f"main collect: error: {pairs}: holds a pair dataset; use another --out"  # CliRunner names the group main


# The first result reaches the driver's progress (its first call is the count of frames to do):
# a run caught there has one scene finished and, with more workers, at most its window more.
FIRST_RESULT = ("cli.common:ProgressBar.__call__", 2)


def resume_command(out, *extra):
    """nrc-data collect of 8 scenes into ``out`` in a process of its own, and its environment."""
    cmd = [sys.executable, "-c", "from cli.data import main; main()", "collect", "--out", str(out), "--scenes", "8",
           *COLLECT_ARGS[2:], *map(str, extra), "--no-progress"]
    return cmd, {**os.environ, "PYTHONPATH": str(ROOT)}


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "Ctrl-C"])
def test_resume_after_a_kill_gives_the_uninterrupted_bytes(tmp_path, sig):
    collect(tmp_path / "ref", tiny_config(scenes=8))
    out = tmp_path / "d"
    # Signalled once it says it has finished a scene, whatever the machine's speed; it takes Ctrl-C
    # as Python does even where the test runner inherited SIGINT ignored (a background job's child).
    proc = start_paused_run(FIRST_RESULT[0], tmp_path / "never", "collect", "--out", out, "--scenes", 8,
                            *COLLECT_ARGS[2:], "--no-progress", calls=FIRST_RESULT[1])
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == (-signal.SIGKILL if sig == signal.SIGKILL else 130), err
    assert not (out / "manifest.json").exists()
    assert len(list((out / "frames").glob("frames-*.tar"))) == 1  # one worker: the scene the driver heard of
    cmd, env = resume_command(out)
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert tree_bytes(out) == tree_bytes(tmp_path / "ref")


def test_a_second_collect_on_the_same_out_is_refused_and_the_first_finishes_intact(tiny_dataset, tmp_path):
    out = tmp_path / "d"
    other = [*COLLECT_ARGS[:4], "--actions", 5, *COLLECT_ARGS[6:]]  # other arguments: it would claim the directory
    line = refused_while_another_runs(run, "nrc_data.sources.collect:render_scene", tmp_path / "gate",
                                      ["collect", "--out", out, *COLLECT_ARGS, "--no-progress"],
                                      ["collect", "--out", out, *other, "--no-progress"])
    assert str(out) in line and "in use by another run" in line and "nrc-data collect" in line
    assert run("verify", out).exit_code == 0
    assert tree_bytes(out) == tree_bytes(tiny_dataset)


def test_collect_on_ray_writes_the_bytes_of_one_local_process(tiny_dataset, ray_cluster, tmp_path):
    result = run("collect", "--out", tmp_path / "r", *COLLECT_ARGS, "--executor", "ray", "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(tmp_path / "r") == tree_bytes(tiny_dataset)  # every shard, the index, the manifest


@pytest.mark.parametrize("how", [["--workers", "2"], ["--executor", "ray"]], ids=["local-2", "ray"])
def test_a_killed_driver_resumes_with_the_same_command_to_the_same_bytes(tmp_path, how, request, monkeypatch):
    collect(tmp_path / "ref", tiny_config(scenes=8))
    if "ray" in how:  # the session's Ray, on 127.0.0.1 only: a driver given its address needs Ray's single-machine mode
        how = [*how, "--ray-address", request.getfixturevalue("ray_cluster")]
        for name, value in LOOPBACK_ONLY.items():
            monkeypatch.setenv(name, value)
    out = tmp_path / "d"
    proc = start_paused_run(FIRST_RESULT[0], tmp_path / "never", "collect", "--out", out, "--scenes", 8,
                            *COLLECT_ARGS[2:], *how, "--no-progress", calls=FIRST_RESULT[1])
    children = child_pids(proc.pid)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    if "ray" not in how:
        assert children  # the worker processes, which must not outlive their run
        wait_until(lambda: not any(is_alive(pid) for pid in children), 60)
    assert not (out / "manifest.json").exists()
    # The driver stopped at its first result, with at most 2 jobs a slot (2 of them) handed out.
    assert 1 <= len(list((out / "frames").glob("frames-*.tar"))) <= 4
    cmd, env = resume_command(out, *how)
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert tree_bytes(out) == tree_bytes(tmp_path / "ref")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "Ctrl-C"])
def test_a_local_ray_started_for_a_run_does_not_outlive_its_driver(tiny_dataset, tmp_path, monkeypatch, sig):
    pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # no cluster given: the run starts a local Ray
    proc = start_paused_run(FIRST_RESULT[0], tmp_path / "never", "collect", "--out", tmp_path / "d", *COLLECT_ARGS,
                            "--executor", "ray", "--no-progress", calls=FIRST_RESULT[1])
    ray = descendants(proc.pid)  # the Ray it started: head, raylet, agents, workers
    assert any("raylet" in name for name in ray.values()), ray
    proc.send_signal(sig)
    assert proc.wait() == (-signal.SIGKILL if sig == signal.SIGKILL else 130)
    # Was: ray::DashboardAgent and ray::RuntimeEnvAgent still running 60 s on; gone in seconds now.
    deadline = time.time() + 30
    while any(is_alive(pid) for pid in ray) and time.time() < deadline:
        time.sleep(0.2)
    assert not [name for pid, name in ray.items() if is_alive(pid)]
    result = run("collect", "--out", tmp_path / "d", *COLLECT_ARGS, "--executor", "ray", "--no-progress")
    assert result.exit_code == 0, result.output  # resumed, on a Ray of its own or the session's
    assert tree_bytes(tmp_path / "d") == tree_bytes(tiny_dataset)


def test_a_local_ray_started_for_a_run_listens_and_connects_on_loopback_only(tiny_dataset, tmp_path, monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # no cluster given: the run starts a local Ray
    gate = tmp_path / "gate"
    proc = start_paused_run(FIRST_RESULT[0], gate, "collect", "--out", tmp_path / "d", *COLLECT_ARGS,
                            "--executor", "ray", "--no-progress", calls=FIRST_RESULT[1])
    try:  # the run waits at its first result, its other tasks running: its Ray at work
        sockets = sockets_of_run(proc.pid)
    finally:
        gate.touch()
        _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert tree_bytes(tmp_path / "d") == tree_bytes(tiny_dataset)
    # Was: every connection between the machine's interface address and itself, listeners on all
    # interfaces (gcs_server, raylet, workers, the driver) or on the interface (RuntimeEnvAgent).
    assert not [s for s in sockets if off_loopback(s)]


def sockets_of_run(pid: int, seconds: float = 1.0) -> set:
    """The TCP and UDP sockets (conftest.inet_sockets) of process ``pid`` and every process below
    it, seen over ``seconds`` from when its Ray's processes have sockets open (the GCS, the raylet,
    a worker; 60 s at most)."""
    seen = set()

    def look() -> bool:
        seen.update(inet_sockets([pid, *descendants(pid)]))
        names = {name for name, *_ in seen}
        return {"gcs_server", "raylet"} <= names and any(name.startswith("ray::") for name in names)

    wait_until(look, 60)
    end = time.time() + seconds
    while time.time() < end:
        look()
        time.sleep(0.05)
    return seen


def off_loopback(sock: tuple) -> bool:
    """Whether a socket (conftest.inet_sockets) is bound, or connected, outside 127.0.0.0/8 (::1)."""
    _, _, local, peer = sock
    return not local.is_loopback or not (peer.is_loopback or peer.is_unspecified)


def test_without_ray_the_ray_executor_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    result = run("collect", "--out", tmp_path / "d", *COLLECT_ARGS, "--executor", "ray", "--no-progress")
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert "pip install 'nrc[ray]'" in result.output


def test_an_address_where_no_cluster_answers_is_a_one_line_error_at_once(tmp_path):
    pytest.importorskip("ray")
    cmd = [sys.executable, "-c", "from cli.data import main; main()", "collect", "--out", str(tmp_path / "d"), *COLLECT_ARGS,
           "--executor", "ray", "--ray-address", "127.0.0.1:1", "--no-progress"]
    result = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                            timeout=120)  # ray.init alone would retry for minutes
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert "--ray-address 127.0.0.1:1: no Ray cluster answers there" in result.stderr


@pytest.mark.parametrize("args,message", [
    (["--workers", "2", "--executor", "ray"], "--workers is for --executor local"),
    (["--ray-address", "10.0.0.1:6379"], "--ray-address needs --executor ray"),
    (["--workers", "0"], "--workers must be at least 1"),
])
def test_executor_options_that_do_not_fit_are_refused_in_one_line(tmp_path, args, message):
    result = run("collect", "--out", tmp_path / "d", *COLLECT_ARGS, *args, "--no-progress")
    assert result.exit_code == 2 and message in result.output and len(result.output.strip().splitlines()) == 1


def test_fields_pick_what_is_rendered_and_the_generator_records_a_choice_other_than_the_default(tiny_dataset, tmp_path):
    import json

    import pyarrow.parquet as pq

    from conftest import SHARD_ARGS
    from nrc_data.contract.fields import DEFAULT_FIELDS

    assert "fields" not in json.loads((tiny_dataset / "manifest.json").read_text())["generator"]  # the default: as before
    out = tmp_path / "d"
    for _ in range(2):  # the second run finds its own claim and resumes (nothing left to do)
        result = run("collect", "--out", out, *COLLECT_ARGS, "--fields", "depth, rgb", "--no-progress")
        assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["generator"]["fields"] == ["rgb", "depth"]  # in sample order
    index = pq.read_table(out / "frames.parquet")
    assert index.column("inst_offset").null_count == index.num_rows and index.column("depth_offset").null_count == 0
    result = run("collect", "--out", out, *COLLECT_ARGS, "--fields", ",".join(DEFAULT_FIELDS), "--no-progress")
    assert result.exit_code == 2 and "differs in fields" in result.output  # other fields: another dataset
    result = run("shard", out, "--out", tmp_path / "p", *SHARD_ARGS, "--no-progress")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "p" / "manifest.json").read_text())["config"]["fields"] == ["rgb", "depth"]


def test_the_fields_options_name_the_field_tables_fields():
    from nrc_data.contract.fields import FIELDS
    from nrc_data.sim.render import RENDERED

    assert f"of {', '.join(RENDERED)} (rgb always)" in " ".join(run("collect", "--help").output.split())
    assert f"of {', '.join(FIELDS)} (rgb always;" in " ".join(run("shard", "--help").output.split())


def test_fields_with_normals_render_them_shard_carries_them_unless_left_out_and_verify_decodes_them(normal_dataset,
                                                                                                 tmp_path):
    import json

    import pyarrow.parquet as pq

    from conftest import NORMALS

    args = ["--scenes", NORMALS["scenes"], "--videos-per-scene", NORMALS["videos_per_scene"], "--actions",
            NORMALS["actions"], "--seed", NORMALS["seed"], "--resolution", NORMALS["resolution"]]
    result = run("collect", "--out", tmp_path / "d", *args, "--fields", "rgb,depth,inst,normal", "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(tmp_path / "d") == tree_bytes(normal_dataset)  # the option is the config's field
    assert json.loads((tmp_path / "d" / "manifest.json").read_text())["generator"]["fields"] == list(NORMALS["fields"])
    assert pq.read_table(tmp_path / "d" / "frames.parquet").column("normal_size").null_count == 0
    shard_args = ["--window", 5, "--split", "train=1", "--no-progress"]
    carried = {f"{side}_normal_{part}" for side in ("src", "tgt") for part in ("offset", "size")}
    for out, fields, columns in (("all", [], carried), ("some", ["--fields", "rgb,depth"], set())):
        result = run("shard", tmp_path / "d", "--out", tmp_path / out, *shard_args, *fields)
        assert result.exit_code == 0, result.output
        names = pq.read_schema(tmp_path / out / "pairs.parquet").names
        assert {name for name in names if "normal" in name} == columns
        result = run("verify", tmp_path / out, "--decode")
        assert result.exit_code == 0 and "images decoded" in result.output, result.output
