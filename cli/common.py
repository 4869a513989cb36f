"""What both command groups share: one-line errors for bad input, and progress bars."""

from __future__ import annotations

import functools
import sys

import click
from tqdm import tqdm

from nrc_data.frames import DatasetError
from nrc_data.tar import TarFormatError


def one_line_errors(fn):
    """Bad input ends the command with one line on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ValueError, DatasetError, TarFormatError, OSError) as e:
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
