"""The store's errors (``backend.data.store`` re-exports them): the API maps them to 404 and 409."""

from __future__ import annotations

from patchmon.errors import PatchmonError


class NotFoundError(PatchmonError, LookupError):
    """An id that is not in the database (the API answers 404)."""


class ConflictError(PatchmonError, ValueError):
    """The database's state forbids the change (the API answers 409)."""


__all__ = ["ConflictError", "NotFoundError"]
