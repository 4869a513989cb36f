"""What both command groups share: one-line errors for bad input, progress bars, and the
options choosing where a command's jobs run."""

from __future__ import annotations

import functools
import sys

import click
from tqdm import tqdm

from nrc_data.executor import EXECUTORS, ExecutorConfig, ExecutorError
from nrc_data.frames import DatasetError
from nrc_data.tar import TarFormatError


def one_line_errors(fn):
    """Bad input ends the command with one line on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ValueError, DatasetError, TarFormatError, OSError, ExecutorError) as e:
            ctx = click.get_current_context()
            click.echo(f"{ctx.find_root().info_name} {ctx.info_name}: error: {e}", err=True)
            sys.exit(2)

    return wrapper


class ProgressBar:
    """A tqdm bar fed with (done, total) counts."""

    def __init__(self, desc: str, unit: str, enabled: bool = True):
        self.bar = None
        self.desc, self.unit, self.enabled = desc, unit, enabled

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None:
            self.bar = tqdm(total=total, desc=self.desc, unit=self.unit, disable=not self.enabled, smoothing=0.1)
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def __enter__(self) -> "ProgressBar":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def executor_options(gpus: bool = False):
    """--executor, --workers, --ray-address (and with ``gpus``, --ray-gpus-per-task), handed to
    the command as one ``executor`` argument: an ExecutorConfig. Put it below one_line_errors,
    which then reports a bad combination in one line."""

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, executor, workers, ray_address, ray_gpus_per_task=0.0, **kwargs):
            config = ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address,
                                    gpus_per_task=ray_gpus_per_task)
            return fn(*args, executor=config, **kwargs)

        options = [
            click.option("--executor", type=click.Choice(EXECUTORS), default="local", show_default=True,
                         help="where the jobs run: local processes, or tasks on a Ray cluster; the output "
                              "does not depend on it"),
            click.option("--workers", default=1, show_default=True,
                         help="--executor local: processes; the output does not depend on it"),
            click.option("--ray-address", default=None, metavar="ADDR",
                         help="--executor ray: the cluster (default: $RAY_ADDRESS, else a local Ray started "
                              "for the run)"),
        ]
        if gpus:
            options.append(click.option("--ray-gpus-per-task", type=float, default=0.0, show_default=True,
                                        metavar="F", help="--executor ray: GPUs each task reserves "
                                                          "(0.25: four per GPU)"))
        for option in reversed(options):
            wrapper = option(wrapper)
        return wrapper

    return decorate
