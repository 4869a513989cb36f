"""Ctrl-C while a command starts: the entry modules (``cli.data``, ``cli.model``) import numpy,
pyarrow, OpenCV and the library before a command runs (half a second, or a second), and a
KeyboardInterrupt raised among those imports printed a traceback of many lines. Their first
statement installs this handler: from then until the command runs (``one_line_errors`` hands
Ctrl-C back to the command, which says what it kept), Ctrl-C ends the process with exit status
130 and one line. Imports nothing but the standard library's lightest modules."""

from __future__ import annotations

import os
import signal
import sys
import threading


class _WhileStarting:
    """The SIGINT handler of a command still starting: one line, exit status 130 (os._exit: an
    import half done has nothing to clean up, and a SystemExit could be caught by it)."""

    def __init__(self, prog: str):
        self.line = f"{prog}: interrupted while starting; nothing was done\n".encode()

    def __call__(self, signum, frame) -> None:
        os.write(2, self.line)
        os._exit(130)


def exit_on_ctrl_c_while_starting(prog: str) -> None:
    """Ctrl-C ends the process as ``prog`` starts, in one line and exit status 130. Not where
    Ctrl-C is ignored (a background job's) or handled already (someone else's), and not in a
    process multiprocessing spawned (which imports the entry module again, as its main's)."""
    if (signal.getsignal(signal.SIGINT) is signal.default_int_handler and "--multiprocessing-fork" not in sys.argv
            and threading.current_thread() is threading.main_thread()):
        signal.signal(signal.SIGINT, _WhileStarting(prog))


def ctrl_c_as_keyboard_interrupt() -> None:
    """Ctrl-C raises KeyboardInterrupt again (where start-up's handler is in place): the running
    command turns it into its line saying what was kept."""
    if isinstance(signal.getsignal(signal.SIGINT), _WhileStarting):
        signal.signal(signal.SIGINT, signal.default_int_handler)
