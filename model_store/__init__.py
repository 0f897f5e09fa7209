"""The model store: a verified, versioned checkpoint store over a directory (``$TACTILE_STORE``).

The contract between ``training`` (which publishes) and ``service`` (which serves); see docs/store.md.
"""

from model_store.errors import (
    ConflictError,
    IntegrityError,
    InvalidReferenceError,
    NotFoundError,
    StoreError,
    StoreFullError,
)
from model_store.safetensors_check import read_safetensors_header
from model_store.store import (
    ENV_ROOT,
    MANIFEST_FILE,
    WEIGHTS_FILE,
    ModelStore,
    SensorRecord,
    VerifyResult,
    VersionInfo,
    check_alias,
    check_name,
    check_version,
    default_root,
    parse_ref,
)

__all__ = [
    "ENV_ROOT",
    "MANIFEST_FILE",
    "WEIGHTS_FILE",
    "ModelStore",
    "SensorRecord",
    "VersionInfo",
    "VerifyResult",
    "StoreError",
    "InvalidReferenceError",
    "NotFoundError",
    "IntegrityError",
    "ConflictError",
    "StoreFullError",
    "read_safetensors_header",
    "check_name",
    "check_alias",
    "check_version",
    "parse_ref",
    "default_root",
]
