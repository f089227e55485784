"""Errors of the service domain; `api/app.py` maps each class to one HTTP status.

Every message says what was wrong and what to send instead.
"""

from __future__ import annotations

from api.errors import GPCError, InputError


class ServiceError(GPCError):
    """Root of the service's own errors."""


class MalformedBody(InputError):
    """A body that cannot be decoded (bad JSON, bad msgpack, a binary array of the wrong size)."""


class UnsupportedMediaType(InputError):
    """A Content-Type the route does not read."""


class BodyTooLarge(InputError):
    """A body or a batch over the configured limit."""


class UnknownFleet(InputError):
    """No fleet with that id."""


class UnknownAgent(InputError):
    """An agent that was not registered in the fleet."""


class AgentConflict(InputError):
    """An agent id registered again with a different spec."""


class SeqTooOld(InputError):
    """A packet older than the out-of-order window: later packets were already applied."""


class SeqConflict(InputError):
    """A seq already accepted, repeated with different content (a seq names one packet)."""


class IdempotencyKeyReused(InputError):
    """An Idempotency-Key sent again with a different request body."""


class NotAuthenticated(ServiceError):
    """No bearer token, or a malformed one."""


class Forbidden(ServiceError):
    """A token that does not open this fleet."""


class Busy(ServiceError):
    """The fleet's queue is full; retry after `retry_after_s`."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class NotReady(ServiceError):
    """The fleet is still rebuilding from its log, or the service is shutting down."""
