"""The errors bad input raises, as opposed to bugs.

The commands print these as one line and exit with status 2. The library names what is wrong
in its own terms: a file, a record, a setting by its field name in backquotes (`` `window` must
be at least 2``); the CLI names the option a user typed for that field (``--window must be at
least 2``). A ``ConfigError`` is a setting out of its range, written so.
"""

from __future__ import annotations


class DatasetError(ValueError):
    """A dataset directory that is missing, of another kind, or inconsistent."""


class ConfigError(ValueError):
    """A setting outside its range. ``field`` names it as its config dataclass does
    (``videos_per_scene``); the message reads after the name ("must be at least 1, got 0")."""

    def __init__(self, field: str, message: str):
        super().__init__(f"`{field}`{'' if message[:1] in ':,' else ' '}{message}")
        self.field, self.message = field, message


MAX_SEED = 2**63 - 1  # int64's largest: a seed past it is a typo (numpy's generators would take it)
MAX_COUNT = 2**31 - 1  # int32's largest: for a count with no bound of its own, past which it is a typo
