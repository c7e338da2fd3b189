"""Unpickling of dataset files that cannot run code.

Grasp-Anything ships prompts and instructions as pickles. A plain ``pickle.load`` of a
file fetched from elsewhere runs whatever callable the file names (``os.system``, ...), so
we unpickle with a ``find_class`` that allows only the few globals plain data needs:

- ``set`` and ``frozenset`` (pickled as calls to the builtins before protocol 4);
- ``_codecs.encode``, which protocols 0-2 use to rebuild ``bytes`` objects.

Lists, dicts, tuples, str, bytes (protocol >= 3), numbers, booleans and None need no global
at all. Everything else raises :class:`UnsafePickleError`. A file that is not a whole pickle
(truncated, damaged, unreadable) raises :class:`CorruptPickleError`, a ``CorruptFile``: the
packer skips that sample and counts it, where a refused global stops it.
"""

from __future__ import annotations

import io
import os
import pickle
from typing import Any

from model.data.sample import CorruptFile

# (module, name) pairs that rebuild plain data and nothing else. "__builtin__" is the
# Python 2 spelling that old pickles carry (our find_class sees the raw module name).
_ALLOWED = frozenset(
    {
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("__builtin__", "set"),
        ("__builtin__", "frozenset"),
        ("_codecs", "encode"),
    }
)


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle asked for a global outside the plain-data allow-list."""


class CorruptPickleError(pickle.UnpicklingError, CorruptFile):
    """A pickle that cannot be read: truncated, damaged or unreadable (``path`` names it)."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, source: str) -> None:
        # utf-8: Python 2 pickles store text as 8-bit str; ASCII (the default) would fail.
        super().__init__(file, encoding="utf-8")
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._source}: refused to load global '{module}.{name}' "
            "(only plain data is allowed: lists, dicts, tuples, sets, str, bytes, numbers)"
        )


def loads(data: bytes, *, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` allowing only plain data; ``source`` names it in error messages."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data), source).load()
    except UnsafePickleError:
        raise
    except Exception as exc:  # truncated or corrupt data: say which file it was
        raise CorruptPickleError(source, f"could not unpickle: {exc}") from exc


def load_pickle(path: str | os.PathLike[str]) -> Any:
    """Read and unpickle the file at ``path`` allowing only plain data."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:  # gone or unreadable since the reader listed it (an I/O error, permissions)
        raise CorruptPickleError(path, f"could not read: {exc.strerror or exc}") from exc
    return loads(data, source=os.fspath(path))
