"""The method registry: every way GPC can localize a fleet, by name.

An explicit dict, not discovery: `gpc replay --method NAME` and the service look names up here.
"""

from __future__ import annotations

from api.errors import InputError
from gpc_server.methods.base import Method, MethodResult
from gpc_server.methods.dead_reckoning import dead_reckoning

METHODS: dict[str, Method] = {
    "dead-reckoning": dead_reckoning,
}


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise InputError(
            f"unknown method {name!r}: choose one of {', '.join(sorted(METHODS))}"
        ) from None


__all__ = ["METHODS", "Method", "MethodResult", "get_method"]
