"""The one exception root of GPC and its per-package subclasses.

This module, like `api/schemas.py`, is a contract leaf: it imports nothing from the project, so
every package may raise these errors without breaking the one-way dependency rule
`api -> gpc_server -> {graph, frontend_model}`.
"""

from __future__ import annotations


class GPCError(Exception):
    """Root of every error GPC raises on purpose. Messages say what is wrong and how to fix it."""


class InputError(GPCError, ValueError):
    """Bad input from a user, a file or the wire (maps to HTTP 4xx)."""


class RunLogError(InputError):
    """A run log that cannot be read: wrong magic, unknown version, truncated or malformed."""


class DatasetError(InputError):
    """A dataset name that is not registered, or data missing from the data directory."""


class GraphError(GPCError):
    """Errors raised by `graph/` (unknown agent, bad factor, solver failure)."""


class ModelError(GPCError):
    """Errors raised by `frontend_model/` (bad checkpoint, wrong scan shape)."""


class MissingDependencyError(GPCError, ImportError):
    """An optional dependency is not installed; the message names the pip install that fixes it."""
