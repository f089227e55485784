"""One router per resource; `ERRORS` documents the error body every route may answer."""

from __future__ import annotations

from typing import Any

from api.models import ErrorPublic


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ErrorPublic} for code in codes}
