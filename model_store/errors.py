"""Errors raised by the model store.

Every failure the store detects is a :class:`StoreError` whose message names the model, version, alias, sensor or
file concerned. The subclasses let the service map failures to HTTP statuses without parsing messages.
"""

from __future__ import annotations


class StoreError(Exception):
    """Base class: anything the store refuses or cannot find."""


class InvalidReferenceError(StoreError, ValueError):
    """A malformed name, alias, version, sensor id or model reference (including path-traversal attempts)."""


class NotFoundError(StoreError, LookupError):
    """A model, version, alias or sensor that does not exist."""


class IntegrityError(StoreError):
    """Stored or uploaded content is wrong: hash mismatch, truncated or malformed safetensors, a pickle, a manifest
    pointing outside its version folder, a checkpoint refused by validation."""


class ConflictError(StoreError):
    """The operation would break something that exists (an alias or sensor still points at a version), or the store
    lock could not be taken in time."""


class StoreFullError(StoreError, OSError):
    """The store's disk is full (ENOSPC) or over quota (EDQUOT): the operation changed nothing; free space and retry."""
