"""Bearer tokens: random, shown once at fleet creation, stored only as a SHA-256 digest.

A token is 32 random bytes (`secrets.token_urlsafe`), so a plain digest (no salt, no slow hash)
is enough: there is nothing to guess a dictionary of. Checks compare digests in constant time.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

TOKEN_PREFIX = "gpct_"
ADMIN_PREFIX = "gpca_"


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def new_admin_token() -> str:
    return ADMIN_PREFIX + secrets.token_urlsafe(32)


def token_digest(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def token_opens(token: str, digest: str) -> bool:
    return hmac.compare_digest(token_digest(token), digest)


def new_fleet_id() -> str:
    return "fl_" + secrets.token_hex(8)
