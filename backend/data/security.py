"""Password hashing (argon2): what the store keeps of a password and how a login is checked."""

from __future__ import annotations

import secrets

from pwdlib import PasswordHash
from pwdlib.hashers.argon2 import Argon2Hasher

MIN_PASSWORD = 8
"""The shortest password accepted (characters)."""

_hasher = PasswordHash((Argon2Hasher(),))
_DUMMY_HASH = _hasher.hash(secrets.token_urlsafe(16))
"""Verified against when a username is unknown, so a miss costs as long as a wrong password."""


def hash_password(password: str) -> str:
    """The argon2 hash of ``password`` (a ``$argon2id$...`` string)."""
    return _hasher.hash(password)


def verify_password(password: str, password_hash: str | None) -> bool:
    """Whether ``password`` matches ``password_hash`` (None: an unknown user, checked against a
    dummy hash so the answer takes as long)."""
    try:
        ok = _hasher.verify(password, password_hash or _DUMMY_HASH)
    except Exception:  # a malformed stored hash never logs anyone in
        return False
    return ok and password_hash is not None


__all__ = ["MIN_PASSWORD", "hash_password", "verify_password"]
