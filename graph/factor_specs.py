"""Plain-data records ("specs") of factors that have no plain form of their own.

A `gtsam.CustomFactor` (RSSI, landmark range, range-bearing, ...) is a Python closure: gtsam
cannot say what it measures. So the builder that makes one is decorated with `@plain_factor`:
each factor it returns is remembered (weakly, as long as the factor lives) with the builder's
name and its arguments as plain data, and `rebuild(spec)` makes the same factor again by calling
the same builder with the same arguments: identical error and Jacobians, bit for bit, provided the
builder is a deterministic function of its arguments (every builder of `graph/` is).
`graph/graph_state.py` stores these specs for the custom factors of a rebase's state.

To make a new builder rebasable, decorate it (one line)::

    from graph.factor_specs import plain_factor

    @plain_factor
    def my_factor(key: int, xy: np.ndarray, value: float, *, sigma: float) -> gtsam.CustomFactor:
        ...

Its arguments must be plain data: bool, int, float, str, None, numeric numpy arrays (copied),
and lists / tuples of these. A factor built with any other argument gets no spec (the reason is
kept), and a graph holding it stops rebasing, saying why. The spec's name is the builder's
`module.qualname`; a restore imports that module (only modules of the `graph` package).
Renaming a builder makes older snapshots unreadable (their restore fails; the fleet then replays
its whole log).

The cost is a few microseconds per decorated factor; the odometry, range and pose factors of the
per-packet hot path are gtsam's own types (plain already) and are not decorated.
"""

from __future__ import annotations

import functools
import importlib
import weakref
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from api.errors import GraphError

_F = TypeVar("_F", bound=Callable[..., Any])
Spec = tuple[str, tuple[Any, ...], dict[str, Any]]  # (builder name, args, kwargs)

_BUILDERS: dict[str, Callable[..., Any]] = {}
# factor -> its spec, or a str saying why it has none; weak: an entry lives as long as its factor
_SPECS: weakref.WeakKeyDictionary[Any, Spec | str] = weakref.WeakKeyDictionary()


class FactorSpecError(GraphError):
    """A factor has no plain-data record, or a record names no known builder."""


class _NotPlain(Exception):
    pass


def _plain(value: Any) -> Any:
    """`value` as plain data (arrays copied); `_NotPlain` if it has none."""
    if value is None or type(value) in (bool, int, float, str):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise _NotPlain(f"an array of dtype {value.dtype}")
        return np.array(value, copy=True)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)  # exact for float64; a float32 widens exactly too
    if type(value) is tuple:
        return tuple(_plain(v) for v in value)
    if type(value) is list:
        return [_plain(v) for v in value]
    raise _NotPlain(f"an argument of type {type(value).__name__}")


def plain_factor(builder: _F) -> _F:
    """Decorate a factor builder: every factor it returns gets a spec (see the module doc)."""
    name = f"{builder.__module__}.{builder.__qualname__}"
    if name in _BUILDERS and _BUILDERS[name] is not builder:
        raise GraphError(f"two factor builders named {name!r}")
    _BUILDERS[name] = builder

    @functools.wraps(builder)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        factor = builder(*args, **kwargs)
        try:
            spec: Spec | str = (
                name,
                tuple(_plain(a) for a in args),
                {k: _plain(v) for k, v in kwargs.items()},
            )
        except _NotPlain as exc:
            spec = f"{name} was called with {exc}, which has no plain form"
        _SPECS[factor] = spec
        return factor

    return wrapper  # type: ignore[return-value]


def spec_of(factor: Any) -> Spec:
    """The spec of a factor made by a `plain_factor` builder; `FactorSpecError` otherwise."""
    try:
        spec = _SPECS.get(factor)
    except TypeError:  # not weak-referenceable: not made by a decorated builder
        spec = None
    if spec is None:
        raise FactorSpecError(
            f"a {type(factor).__name__} built outside a @plain_factor builder "
            "(graph/factor_specs.py) has no plain form"
        )
    if isinstance(spec, str):
        raise FactorSpecError(spec)
    return spec


def rebuild(name: str, args: Any, kwargs: Any) -> Any:
    """The factor a spec records, built again by the same builder."""
    builder = _BUILDERS.get(name)
    parts = name.split(".")
    for n in range(len(parts) - 1, 0, -1):  # the defining module, if not imported yet
        if builder is not None or parts[0] != "graph":
            break
        try:
            importlib.import_module(".".join(parts[:n]))
        except ImportError:
            continue
        builder = _BUILDERS.get(name)
    if builder is None:
        raise FactorSpecError(f"no @plain_factor builder named {name!r} (renamed or removed?)")
    factor = builder(*args, **dict(kwargs))
    _SPECS[factor] = (name, tuple(args), dict(kwargs))
    return factor


def builders() -> list[str]:
    """The names of the registered builders (those imported so far)."""
    return sorted(_BUILDERS)
