"""The Python client of the LLGD grasp service: ``GraspClient`` / ``AsyncGraspClient``,
typed results, one exception family, and ``draw`` for pictures (the ``draw`` extra).

The public API is exactly ``__all__``; everything under a leading underscore may change.
"""

from ._client import (DEFAULT_CONNECT_TIMEOUT_S, DEFAULT_TIMEOUT_S, DEFAULT_URL, AsyncGraspClient, GraspClient,
                      __version__)
from ._drawing import draw
from ._errors import APIError, ConnectionFailed, LLGDError, RequestTimeout
from ._results import Grasp, GraspResult
from ._retry import DEFAULT_RETRIES, Retry

__all__ = [
    "GraspClient",
    "AsyncGraspClient",
    "Grasp",
    "GraspResult",
    "LLGDError",
    "APIError",
    "ConnectionFailed",
    "RequestTimeout",
    "Retry",
    "draw",
    "DEFAULT_URL",
    "DEFAULT_TIMEOUT_S",
    "DEFAULT_CONNECT_TIMEOUT_S",
    "DEFAULT_RETRIES",
    "__version__",
]
