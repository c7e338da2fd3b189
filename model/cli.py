"""One-line errors for the commands a user runs: a user's mistake (a path that is not there,
a bad config key or value, a dataset that is not in its source's layout, a stale pack, a
tower folder that cannot be used) is printed as ``error: <what, and the fix>`` on stderr and
the command exits 2; anything else is the project's own bug and keeps its traceback.

Each command ends with

    if __name__ == "__main__":
        cli.run(main)                     # or cli.run(main, BundleError): a command's own types

and builds its argument parser with ``cli.Parser`` (argparse's own refusals, one line too).
What counts as a user's mistake is decided by type, never by message: ``UserError`` and its
``ConfigError`` (raised where a command refuses its input: model/config.py's keys and
values), the project's own refusal types (``user_errors``), and the ``OSError``s of a path
(a missing file or folder). A plain ``ValueError`` or ``KeyError`` is a bug: it is not hidden.
``LLGD_TRACEBACK=1`` shows the traceback of a user's mistake too.

This module imports nothing of the project's at its top, so that any module (model/config.py)
can raise its types without an import cycle.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Callable, NoReturn

USAGE_ERROR = 2  # what argparse exits with on a bad command line: the same for every user's mistake
TRACEBACK_ENV = "LLGD_TRACEBACK"

# the OSErrors that are about a path the user gave (a missing --checkpoint, data.root that is
# a file, a run_dir on a read-only disk); others (a full disk, a broken pipe) keep their traceback
PATH_ERRORS: tuple[type[OSError], ...] = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)


class UserError(Exception):
    """A mistake of the user's: its message is one line that names the thing and the fix."""


class ConfigError(UserError, ValueError):
    """A config key or value that cannot be used (a ValueError, as config errors always were)."""


def user_errors() -> tuple[type[BaseException], ...]:
    """The exception types that are a user's mistake. The project's refusal types are
    imported here, when a command fails, not when this module is: model/config.py imports it."""
    from .data.sample import CorruptFile, DatasetLayoutError
    from .towers import TowerError
    from .trainset import ShardError

    # CorruptFile: a damaged image or label met outside a pack (which skips and counts them),
    # e.g. a test sample in model.evaluate: the file is named, the user replaces it
    return (UserError, DatasetLayoutError, CorruptFile, TowerError, ShardError) + PATH_ERRORS


def one_line(exc: BaseException) -> str:
    """The exception's message on one line; a path error as ``<path>: <what>``."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    # a message that lists things over several lines stays readable joined with "; "
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())


def run(main: Callable[[], object], *also: type[BaseException]) -> None:
    """Call ``main()``; a user's mistake (``user_errors()``, and the types in ``also``) is
    printed as one line on stderr and exits 2; every other exception propagates."""
    try:
        main()
    except BaseException as exc:  # noqa: BLE001 - sorted by type below; the rest is re-raised
        if os.environ.get(TRACEBACK_ENV) or not isinstance(exc, user_errors() + also):
            raise
        print(f"error: {one_line(exc)}", file=sys.stderr, flush=True)
        sys.exit(USAGE_ERROR)


class Parser(argparse.ArgumentParser):
    """argparse's parser whose refusals (a missing or unknown option) are a ``UserError``:
    one line through ``run``, not the usage and a second line. Its name is the command the
    user typed (``python -m model.train``), not the file's (``train.py``)."""

    def __init__(self, *args, **kwargs) -> None:
        # the module building the parser is the one run with -m (not one a test calls main() of)
        spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        if "prog" not in kwargs and not args and spec is not None and sys._getframe(1).f_globals.get("__name__") == "__main__":
            kwargs["prog"] = f"python -m {spec.name}"
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UserError(f"{self.prog}: {message} (see {self.prog} --help)")
