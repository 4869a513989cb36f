"""A local Ray started for one run, which does not outlive the run's process, however it ends.

A driver's own ``ray.init()`` starts the Ray processes as its children, but when the driver is
killed (SIGKILL, the OOM killer) some of them outlive it: Ray's agents (``ray::DashboardAgent``,
``ray::RuntimeEnvAgent``, started even with the dashboard off) went on for about a minute.
So the executor starts the local Ray in a process of its own (``local_ray``): this module, run
as ``python -m nrc_data.run.ray_head``, in a session of its own. It starts the head, prints
its address, and reads its stdin, a pipe from the driver, until it ends: the driver closed it
(the run is over) or the driver died (the kernel closes it, however the driver ended). Then it
stops Ray and ends every process left in its session, all of them Ray's.

That Ray stays on loopback (``LOOPBACK_ONLY``): a run on one machine uses no network interface,
on a laptop on a shared network, on CI, or in a sandbox that allows loopback only.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Ray's single-machine mode, the one it takes on macOS and Windows: the node's address is
# 127.0.0.1 instead of the network interface's, so the GCS, the raylet and its object manager,
# the agents and the workers listen and connect on loopback only, and no other node can join.
# Ray reads it when it is imported, so it goes in the head's environment, which every Ray
# process inherits. (ray.init(_node_ip_address="127.0.0.1") does not do it: Ray swaps a
# loopback address for the interface's.)
LOOPBACK_ONLY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


class HeadFailed(RuntimeError):
    """The local Ray head could not start (its last line of error output says why)."""


GRACE_S = 2.0  # between SIGTERM and SIGKILL for what ray.shutdown left
HEAD_WAIT_S = 180.0  # how long a head that has failed, or been told to stop, gets to exit before SIGKILL


@contextlib.contextmanager
def local_ray(cpus: int | None = None):
    """Start a local Ray head on 127.0.0.1, tied to this process, offering ``cpus`` CPUs (None:
    this machine's); yield its address, for this process's ``ray.init`` inside the block. On
    leaving, the head and every Ray process are stopped before this returns."""
    command = [sys.executable, "-m", "nrc_data.run.ray_head", *([] if cpus is None else [str(cpus)])]
    with tempfile.TemporaryFile("w+") as log:  # Ray's warnings: a pipe nobody reads could fill and block it
        head = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True,
                                env={**os.environ, **LOOPBACK_ONLY}, start_new_session=True)
        try:
            address = head.stdout.readline().strip()  # the head's one line, or "" if it failed
            if not address:
                head.wait(timeout=HEAD_WAIT_S)
                log.seek(0)
                lines = log.read().strip().splitlines() or [f"exit status {head.returncode}"]
                raise HeadFailed(f"could not start a local Ray: {lines[-1]}")
            with _single_machine_driver():
                yield address
        finally:
            _stop(head)


@contextlib.contextmanager
def _single_machine_driver():
    """Ray's single-machine mode in this process too, the driver: in cluster mode its ray.init
    swaps the head's 127.0.0.1 for the network interface's address, where nothing of that Ray
    listens. LOOPBACK_ONLY is read when Ray is imported, which here may have happened already,
    so the flag Ray made of it is set instead; once connected, Ray takes this process's node
    address from the node it joined."""
    from ray._private import ray_constants

    cluster_mode = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = cluster_mode


def _stop(head: subprocess.Popen) -> None:
    """Close the head's stdin (its signal to stop Ray, as the driver's death would be) and wait
    until it has; SIGKILL its session if it hangs."""
    head.stdin.close()
    try:
        head.wait(timeout=HEAD_WAIT_S)
    except subprocess.TimeoutExpired:
        os.killpg(head.pid, signal.SIGKILL)
        head.wait()


def session_processes() -> list[int]:
    """The other processes of this process's session (Ray's, in the head's own session)."""
    sid, me, found = os.getsid(0), os.getpid(), []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and int(stat.parent.name) != me and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def end_session() -> None:
    """SIGTERM every other process of this session, then SIGKILL those left after GRACE_S."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        deadline = time.monotonic() + GRACE_S
        for pid in session_processes():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        while session_processes() and time.monotonic() < deadline and sig == signal.SIGTERM:
            time.sleep(0.05)


def main() -> None:
    """``python -m nrc_data.run.ray_head [CPUS]``: the head, run by ``local_ray``."""
    import ray

    cpus = int(sys.argv[1]) if len(sys.argv) > 1 else None
    ray.init(address="local", num_cpus=cpus, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING)
    print(ray.get_runtime_context().gcs_address, flush=True)
    try:
        sys.stdin.read()  # until the driver closes it or dies
    finally:
        ray.shutdown()
        end_session()


if __name__ == "__main__":
    main()
