"""A local Ray started for one run, which does not outlive the run's process, however it ends.

A driver's own ``ray.init()`` starts the Ray processes as its children, but when the driver is
killed (SIGKILL, the OOM killer) some of them outlive it: Ray's agents (``ray::DashboardAgent``,
``ray::RuntimeEnvAgent``, started even with the dashboard off) went on for about a minute.
So the executor starts the local Ray in a process of its own (``local_ray``): this module, run
as ``python -m nrc_data.run.ray_head``, in a session of its own. It starts the head, prints
its address, and reads its stdin, a pipe from the driver, until it ends: the driver closed it
(the run is over) or the driver died (the kernel closes it, however the driver ended). Then it
stops Ray and ends every process left in its session, all of them Ray's.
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

class HeadFailed(RuntimeError):
    """The local Ray head could not start (its last line of error output says why)."""


GRACE_S = 2.0  # between SIGTERM and SIGKILL for what ray.shutdown left
HEAD_WAIT_S = 180.0  # how long a head that has failed, or been told to stop, gets to exit before SIGKILL


@contextlib.contextmanager
def local_ray():
    """Start a local Ray head tied to this process; yield its address (for ``ray.init``). On
    leaving, the head and every Ray process are stopped before this returns."""
    with tempfile.TemporaryFile("w+") as log:  # Ray's warnings: a pipe nobody reads could fill and block it
        head = subprocess.Popen([sys.executable, "-m", "nrc_data.run.ray_head"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=log, text=True, start_new_session=True)
        try:
            address = head.stdout.readline().strip()  # the head's one line, or "" if it failed
            if not address:
                head.wait(timeout=HEAD_WAIT_S)
                log.seek(0)
                lines = log.read().strip().splitlines() or [f"exit status {head.returncode}"]
                raise HeadFailed(f"could not start a local Ray: {lines[-1]}")
            yield address
        finally:
            _stop(head)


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
    import ray

    ray.init(address="local", include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    print(ray.get_runtime_context().gcs_address, flush=True)
    try:
        sys.stdin.read()  # until the driver closes it or dies
    finally:
        ray.shutdown()
        end_session()


if __name__ == "__main__":
    main()
