"""What both command groups share: one-line errors for bad input, a line and exit 130 on
Ctrl-C, progress bars, and the options choosing where a command's jobs run."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import inspect
import os
import re
import sys
import time
import traceback
import types
import typing

import click
from tqdm import tqdm

from cli.startup import ctrl_c_as_keyboard_interrupt
from nrc_data.contract.tar import TarFormatError
from nrc_data.run.errors import DatasetError
from nrc_data.run.executor import EXECUTORS, ExecutorConfig, ExecutorError
from nrc_data.run.typed import field_docs

TRACEBACK_VARIABLE = "NRC_TRACEBACK"  # set to 1: one-line errors show their traceback too


def one_line_errors(fn):
    """Bad input ends the command with one line on stderr and exit status 2. A setting the
    library names by its field in backquotes (`` `videos_per_scene` ``) is named as the
    command's option for it (``--videos-per-scene``). With ``NRC_TRACEBACK=1`` in the
    environment the traceback comes first: a bug that raises ValueError or OSError would
    otherwise pass for bad input. Ctrl-C outside a command's own ``on_ctrl_c`` block is exit
    130 and a line too; a closed stdout (``| head``) ends it quietly with 141."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            with on_ctrl_c(EARLY_CTRL_C):  # before (or outside) the block where a command says what it kept
                ctrl_c_as_keyboard_interrupt()  # start-up's handler hands over
                return fn(*args, **kwargs)
        except BrokenPipeError:  # stdout's reader left (`| head`): the work is done, there is no one to tell
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nor a second error at exit's flush
            sys.exit(141)  # as a shell reports a command that SIGPIPE ended
        except (ValueError, DatasetError, TarFormatError, OSError, ExecutorError) as e:
            ctx = click.get_current_context()
            if os.environ.get(TRACEBACK_VARIABLE, "") not in ("", "0"):
                traceback.print_exc(file=sys.stderr)
            click.echo(f"{ctx.find_root().info_name} {ctx.info_name}: error: {in_cli_terms(str(e), ctx)}", err=True)
            sys.exit(2)

    return wrapper


EARLY_CTRL_C = "nothing is left half-written (every write is atomic): run the same command again"


@contextlib.contextmanager
def on_ctrl_c(kept: str | typing.Callable[[], str]):
    """Ctrl-C in the block ends the command with exit status 130 (as a shell does) and one line
    on stderr saying what was kept (``kept``, or what it returns when the interrupt comes), not
    click's bare "Aborted!" and exit 1."""
    try:
        yield
    except KeyboardInterrupt:
        ctx = click.get_current_context()
        said = kept() if callable(kept) else kept
        click.echo(f"{ctx.find_root().info_name} {ctx.info_name}: interrupted; {said}", err=True)
        sys.exit(130)


_FIELD = re.compile(r"`(\w+)`")  # a setting named in a library message


def in_cli_terms(line: str, ctx: click.Context) -> str:
    """A library's line (an error's, a warning's) with each setting it names as the command's
    option for it (the option whose parameter has the field's name, or that sets the field:
    ``gpus_per_task``, --ray-gpus-per-task), or as the bare field name."""
    options, fields = {}, {}
    for param in ctx.command.params:
        if isinstance(param, click.Option):
            flag = max(param.opts, key=len)
            options[param.name] = options[flag.lstrip("-").replace("-", "_")] = flag
            if isinstance(param, FieldOption):
                fields[param.source[1]] = flag
    options = {**fields, **options}  # a parameter's own name first
    return _FIELD.sub(lambda m: options.get(m.group(1), m.group(1)), line)


class FieldOption(click.Option):
    """An option setting a config dataclass's field or a library function's parameter
    (``source``: the owner and the name), whose default is written there alone. An option taking
    a field's value as text writes the default so (``as_text``) and reads a value given
    (``from_text``: the text to the field's value, in the command, whose errors are one line)."""

    def __init__(self, *decls, source: tuple, as_text=None, from_text=None, **kwargs):
        super().__init__(*decls, **kwargs)
        self.source, self.as_text, self.from_text = source, as_text, from_text

    def field_value(self, value):
        """The field's value of the option's ``value`` (None, unset, as it is)."""
        return value if self.from_text is None or value is None else self.from_text(value)


_NONE = object()  # a field or parameter without a default


def default_of(owner, name: str):
    """The default of field ``name`` of the dataclass ``owner``, or of parameter ``name`` of the
    function ``owner`` (``_NONE`` where it has none)."""
    if dataclasses.is_dataclass(owner):
        field = next(f for f in dataclasses.fields(owner) if f.name == name)
        if field.default is not dataclasses.MISSING:
            return field.default
        return _NONE if field.default_factory is dataclasses.MISSING else field.default_factory()
    default = inspect.signature(owner).parameters[name].default
    return _NONE if default is inspect.Parameter.empty else default


def field_option(owner, name: str, *decls: str, fallback: str | None = None, as_text=None, from_text=None,
                 **kwargs):
    """A click option setting field (or parameter) ``name`` of ``owner`` (see FieldOption): its
    default the owner's, shown; with ``fallback``, unset (None) and its help saying what it
    falls back to (a preset's value, a resumed run's); with ``default=None``, unset and silent
    (a flag setting the field only when given). A dataclass field gives the option its type and,
    unless ``help`` is given, its help (its docstring's first paragraph). ``as_text`` and
    ``from_text`` write a default the option takes as text (a split, a list) and read a value
    given. ``decls`` default to ``--name``."""
    default = default_of(owner, name)
    if dataclasses.is_dataclass(owner):
        kind = typing.get_type_hints(owner)[name]
        if typing.get_origin(kind) in (typing.Union, types.UnionType):  # X | None: X
            kind = next(a for a in typing.get_args(kind) if a is not type(None))
        kwargs.setdefault("help", field_docs(owner).get(name, ""))
        if kind is bool:
            kwargs.setdefault("is_flag", True)
        elif kind in (int, float):
            kwargs.setdefault("type", kind)
    if fallback is not None:
        kwargs["help"] += f"  [default: {fallback}]"
        kwargs["default"] = None
    elif default is _NONE:
        kwargs.setdefault("required", True)
    elif "required" not in kwargs and "default" not in kwargs:
        kwargs["default"] = as_text(default) if as_text and default is not None else default
        kwargs.setdefault("show_default", default is not None)
    return click.option(*(decls or ("--" + name.replace("_", "-"),)), cls=FieldOption, source=(owner, name),
                        as_text=as_text, from_text=from_text, **kwargs)


def bound_values(owner, values: dict) -> dict:
    """The values, by field name, that the current command's options bound to fields of ``owner``
    take in ``values`` (the command's arguments by parameter name), read as FieldOption reads
    them; unset options' (None) too."""
    return {param.source[1]: param.field_value(values[param.name]) for param in click.get_current_context().command.params
            if isinstance(param, FieldOption) and param.source[0] is owner and param.name in values}


def config_from(cls, values: dict, **fields):
    """``cls`` made of the command's ``values`` (by parameter name) of the options bound to its
    fields (``bound_values``), each section of it (a field that is a dataclass) the same way
    where an option is bound to one of the section's fields, and the ``fields`` the command sets
    itself: a command passes its values through, as they come."""
    sections = {f.name: kind for f in dataclasses.fields(cls)
                if dataclasses.is_dataclass(kind := typing.get_type_hints(cls)[f.name])}
    bound = {param.source[0] for param in click.get_current_context().command.params if isinstance(param, FieldOption)}
    made = {name: config_from(kind, values) for name, kind in sections.items() if kind in bound}
    return cls(**bound_values(cls, values), **made, **fields)


class ProgressBar:
    """Progress fed with (done, total) counts, and figures to show beside them: a tqdm bar where
    stderr is a terminal; elsewhere (a log file, a pipe: tqdm's redraws would make one endless
    line) a short line every ``EVERY_PERCENT`` % or ``EVERY_S`` seconds, and the last state at
    the end."""

    EVERY_PERCENT, EVERY_S = 5, 10.0

    def __init__(self, desc: str, unit: str, enabled: bool = True):
        self.desc, self.unit, self.enabled = desc, unit, enabled
        self.bar = None
        self.file = None  # stderr, as it is when the first count comes (CliRunner swaps it)
        self.start = time.monotonic()
        self.shown = self.latest = None  # lines mode: the (done, total, figures) last printed, and last given
        self.shown_at = 0.0

    def __call__(self, done: int, total: int, **figures) -> None:
        if not self.enabled:
            return
        if self.file is None:
            self.file = sys.stderr
            if _is_terminal(self.file):
                self.bar = tqdm(total=total, desc=self.desc, unit=self.unit, smoothing=0.1, file=self.file)
        if self.bar is not None:
            if figures:
                self.bar.set_postfix(figures, refresh=False)
            self.bar.update(done - self.bar.n)
            return
        self.latest = (done, total, figures)
        if self.shown is None or self._due(done, total):
            self._print()

    def _due(self, done: int, total: int) -> bool:
        shown_done, shown_total, _ = self.shown
        step = max(1, total * self.EVERY_PERCENT // 100)
        return (done // step > shown_done // step or done == total != shown_done or total != shown_total
                or time.monotonic() - self.shown_at >= self.EVERY_S)

    def _print(self) -> None:
        done, total, figures = self.latest
        extra = "".join(f", {name} {value}" for name, value in figures.items())
        if self.unit == "%":  # counts that are percentages already
            count = f"{done}%"
        else:
            units = self.unit + ("es" if self.unit.endswith(("ch", "sh", "s", "x")) else "s")
            count = f"{done}/{total} {units}" + (f" ({100 * done // total}%)" if total else "")
        print(f"{self.desc}: {count}, {time.monotonic() - self.start:.0f} s{extra}", file=self.file, flush=True)
        self.shown, self.shown_at = self.latest, time.monotonic()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.latest is not None and self.latest != self.shown:
            self._print()

    def __enter__(self) -> "ProgressBar":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _is_terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def executor_options(gpus: bool = False):
    """--executor, --workers, --ray-address (and with ``gpus``, --ray-gpus-per-task), handed to
    the command as one ``executor`` argument: an ExecutorConfig. Put it below one_line_errors,
    which then reports a bad combination in one line."""

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, executor, workers, ray_address, **kwargs):
            gpus = {"gpus_per_task": kwargs.pop("ray_gpus_per_task")} if "ray_gpus_per_task" in kwargs else {}
            config = ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address, **gpus)
            return fn(*args, executor=config, **kwargs)

        options = [
            field_option(ExecutorConfig, "kind", "--executor", type=click.Choice(EXECUTORS),
                         help="where the jobs run: local processes, or tasks on a Ray cluster; the output "
                              "does not depend on it"),
            field_option(ExecutorConfig, "workers", help="--executor local: processes; the output does not depend on it"),
            click.option("--ray-address", default=None, metavar="ADDR",
                         help="--executor ray: the cluster (default: $RAY_ADDRESS, else a local Ray started "
                              "for the run)"),
        ]
        if gpus:
            options.append(field_option(ExecutorConfig, "gpus_per_task", "--ray-gpus-per-task", metavar="F",
                                        help="--executor ray: GPUs each task reserves (0.25: four per GPU)"))
        for option in reversed(options):
            wrapper = option(wrapper)
        return wrapper

    return decorate
