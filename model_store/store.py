"""The checkpoint store: versioned, verified models and sensor records over a plain directory.

Layout (see docs/architecture.md and docs/store.md)::

    $TACTILE_STORE/
      models/<name>/<version>/model.safetensors
      models/<name>/<version>/manifest.json   # {name, version, created, parent, files: {file: sha256}, checkpoint}
      models/<name>/aliases.json              # {"latest": "3", "production": "2"}, replaced atomically
      sensors/<id>.json                       # {id, model, preprocess_overrides, notes, created}
      .tmp/                                   # publishes and atomic writes in flight; never read

Hidden bookkeeping next to these: ``.lock`` (the writers' lock), ``.generation`` (a counter bumped on every
change) and ``models/<name>/.last_version`` (high-water mark, so a removed version number is never reused).

Crash safety rests on three POSIX facts: a rename within one filesystem is atomic, ``fsync`` of a file and then of
its directory makes the data and the name durable, and an ``flock`` dies with its process. A version is built in
``.tmp/`` and renamed into place whole, so a reader either sees all of it or none of it. Every mutation stages all
its files before it moves anything and undoes its steps if one fails (:class:`_Change`), so a full disk changes
nothing (:class:`StoreFullError`).
"""

from __future__ import annotations

import contextlib
import copy
import errno
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import socket
import stat
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from model_store.errors import (
    ConflictError,
    IntegrityError,
    InvalidReferenceError,
    NotFoundError,
    StoreError,
    StoreFullError,
)
from model_store.safetensors_check import read_safetensors_header

log = logging.getLogger(__name__)

ENV_ROOT = "TACTILE_STORE"


def default_root() -> Path:
    """The store used when none is given: ``$TACTILE_STORE``, else per user outside any checkout
    (``$XDG_DATA_HOME/tactile/store``, i.e. ``~/.local/share/tactile/store``), so ``tactile-train --publish``,
    ``tactile-store`` and ``tactile-serve`` find the same one wherever they are started."""
    env = os.environ.get(ENV_ROOT)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "tactile" / "store"


# Test hook: a publish calls os._exit at the named step (see _crash_point); unset in normal use.
ENV_CRASH_AT = "TACTILE_STORE_CRASH_AT"
CRASH_STEPS = ("copied", "validated", "locked", "manifest", "renamed", "aliased")

WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "manifest.json"
ALIASES_FILE = "aliases.json"
LAST_VERSION_FILE = ".last_version"

MAX_JSON_BYTES = 16 * 1024 * 1024
# A .tmp entry whose owner cannot be checked (other host, unparsable name) is stale after this long.
STALE_TMP_SECONDS = 3600
LOCK_TIMEOUT_SECONDS = 60.0
_CHUNK = 1 << 20

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_FILE_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
_VERSION_RE = re.compile(r"[1-9][0-9]{0,17}")
_SHA256_RE = re.compile(r"[0-9a-f]{64}")
_RESERVED_KEYS = ("name", "version", "created", "parent", "files")


def _utcnow() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def _crash_point(step: str) -> None:
    # Lets the crash-consistency tests stop a publish dead at an exact step, like a power cut or kill -9.
    if os.environ.get(ENV_CRASH_AT) == step:
        os._exit(86)


# --------------------------------------------------------------------------------------------- validation


def check_name(value: Any, what: str = "name") -> str:
    """A model name, alias or sensor id: 1-64 of ``[A-Za-z0-9_.-]``, starting alphanumeric, no ``..``."""
    if not isinstance(value, str) or not _NAME_RE.fullmatch(value) or ".." in value:
        raise InvalidReferenceError(
            f"invalid {what} {value!r}: use 1-64 characters from A-Z a-z 0-9 _ . -, starting with a letter or "
            "digit, without '..' or '/'"
        )
    return value


def check_alias(value: Any) -> str:
    check_name(value, "alias")
    if _VERSION_RE.fullmatch(value) or value.isdigit():
        raise InvalidReferenceError(f"invalid alias {value!r}: an alias cannot be a number (numbers are versions)")
    return value


def check_version(value: Any) -> str:
    """Versions are positive integers written as strings; an int is accepted too."""
    if isinstance(value, int) and not isinstance(value, bool):
        value = str(value)
    if not isinstance(value, str) or not _VERSION_RE.fullmatch(value):
        raise InvalidReferenceError(f"invalid version {value!r}: versions are positive integers (1, 2, ...)")
    return value


def check_file_name(value: Any, label: str) -> str:
    """A file listed in a manifest must be a plain name inside its version folder."""
    if not isinstance(value, str) or not _FILE_RE.fullmatch(value) or ".." in value or value == MANIFEST_FILE:
        raise IntegrityError(
            f"{label}: manifest lists file {value!r}, which is not a plain file name inside the version folder; refused"
        )
    return value


def parse_ref(ref: Any) -> tuple[str, str | None]:
    """``name`` | ``name:alias`` | ``name:version`` -> (name, selector or None)."""
    if not isinstance(ref, str) or not ref:
        raise InvalidReferenceError(f"invalid model reference {ref!r}: expected NAME, NAME:ALIAS or NAME:VERSION")
    name, sep, sel = ref.partition(":")
    check_name(name, "model name")
    if not sep:
        return name, None
    if _VERSION_RE.fullmatch(sel):
        return name, sel
    if not sel:
        raise InvalidReferenceError(f"invalid model reference {ref!r}: nothing after ':'")
    return name, check_alias(sel)


# --------------------------------------------------------------------------------------------- file helpers


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_all(fd: int, data: bytes | bytearray | memoryview) -> None:
    view = memoryview(data).cast("B")
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _write_new_file(path: Path, payload: bytes, durable: bool = True, mode: int = 0o644) -> None:
    """Create ``path`` (which must not exist) holding ``payload``; fsynced when ``durable``. Removed again if any
    step fails, so a full disk leaves no partial file behind."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode)
    try:
        _write_all(fd, payload)
        if durable:
            os.fsync(fd)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(path)
        raise
    os.close(fd)


_FULL_ERRNOS = {errno.ENOSPC: "is full (no space left on device)", errno.EDQUOT: "is over its disk quota"}


@contextlib.contextmanager
def _store_full_on_enospc(what: str) -> Iterator[None]:
    """Turn ENOSPC / EDQUOT from any write of ``what`` into :class:`StoreFullError`. Every mutation stages its files
    before it changes anything visible and undoes what it did on a failure, so the message can say so."""
    try:
        yield
    except StoreError:
        raise
    except OSError as exc:
        why = _FULL_ERRNOS.get(exc.errno)
        if why is None:
            raise
        err = StoreFullError(f"{what}: the model store's disk {why}; nothing was changed. Free space and retry.")
        err.errno = exc.errno
        raise err from None


class _Change:
    """One store mutation as a list of steps (file replaces, folder renames, deletions), staged first, then applied.

    ``write`` creates and fsyncs the new content next to nothing visible (in ``stage_dir``) and hard-links the file
    it replaces, so every byte a change needs is allocated before :meth:`apply` moves anything. ``apply`` performs
    the steps in order (each a rename: atomic, and a rename onto an existing name needs no new space) and, if one of
    them fails, undoes the ones already done in reverse order, so the store is left exactly as it was. Staged and
    undo files carry the writer's host--pid--uuid tag, so a crash leaves only entries :meth:`ModelStore.clean_tmp`
    recognises as dead.
    """

    def __init__(self, store: ModelStore, stage_dir: Path | None = None):
        self.store = store
        self.stage_dir = stage_dir  # None: the store's .tmp/; else each file is staged beside its target
        self.tag = store._tag()
        self.steps: list[tuple] = []
        self.scratch: list[Path] = []  # staged / undo files to remove when done
        self.dirs: set[Path] = set()  # directories to fsync after apply
        self.touched: dict[Path, os.stat_result] = {}  # directories whose mtime an abort restores
        self.created: list[Path] = []  # folders made while staging, removed by an abort
        self._n = 0

    def _scratch_path(self, target: Path, suffix: str) -> Path:
        self._n += 1
        where = self.stage_dir if self.stage_dir is not None else self.store._tmp
        if where == "beside":
            where = target.parent
        self._remember(where)
        p = where / f".{self.tag}.{self._n}.{target.name}.{suffix}"
        self.scratch.append(p)
        return p

    def _remember(self, d: Path) -> None:
        if d not in self.touched:
            with contextlib.suppress(FileNotFoundError):
                self.touched[d] = os.stat(d)

    def write(self, target: Path, payload: bytes, durable: bool = True, mode: int = 0o644) -> None:
        self._remember(target.parent)
        new = self._scratch_path(target, "new")
        _write_new_file(new, payload, durable=durable, mode=mode)
        undo = None
        if os.path.lexists(target):
            undo = self._scratch_path(target, "undo")
            try:
                os.link(target, undo, follow_symlinks=False)
            except OSError as exc:
                if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EXDEV, errno.EMLINK):
                    raise
                with open(target, "rb") as f:  # no hard links here: keep a copy instead
                    _write_new_file(undo, f.read(), durable=False)
        self.steps.append(("replace", new, target, undo))
        if durable:
            self.dirs.add(target.parent)

    def remove_file(self, target: Path) -> None:
        self._remember(target.parent)
        undo = self._scratch_path(target, "undo")
        os.link(target, undo, follow_symlinks=False)
        self.steps.append(("unlink", target, undo))
        self.dirs.add(target.parent)

    def mkdir(self, path: Path) -> None:
        self._remember(path.parent)
        self.steps.append(("mkdir", path))
        self.dirs.add(path.parent)

    def rename_dir(self, src: Path, dst: Path) -> None:
        """Move a whole folder (a version into place, or out to be deleted); ``dst`` must not exist yet."""
        self._remember(src.parent)
        self._remember(dst.parent)
        self.steps.append(("rename", src, dst))
        self.dirs.update((src.parent, dst.parent))

    def new_dir(self, path: Path) -> None:
        """Create a folder now (files are staged in it); removed again if the change fails."""
        self._remember(path.parent)
        os.mkdir(path)
        self.created.append(path)
        self.dirs.add(path.parent)

    def mark(self, step: str) -> None:
        self.steps.append(("mark", step))

    def bump_generation(self) -> None:
        path = self.store.root / ".generation"
        try:
            n = int(path.read_text().strip() or 0)
        except (FileNotFoundError, ValueError):
            n = 0
        # Not fsynced: after a power cut every reader restarts anyway; the dir mtimes in generation() cover a crash
        # between a change and this bump.
        self.write(path, f"{n + 1}\n".encode(), durable=False)
        self.dirs.discard(path.parent)

    @staticmethod
    def _do(step: tuple) -> None:
        kind = step[0]
        if kind == "replace":
            os.replace(step[1], step[2])
        elif kind == "unlink":
            os.unlink(step[1])
        elif kind == "mkdir":
            os.mkdir(step[1])
        elif kind == "rename":
            os.rename(step[1], step[2])
        elif kind == "mark":
            _crash_point(step[1])

    @staticmethod
    def _undo(step: tuple) -> None:
        kind = step[0]
        if kind == "replace":
            if step[3] is not None:
                os.replace(step[3], step[2])
            else:
                os.unlink(step[2])
        elif kind == "unlink":
            os.replace(step[2], step[1])
        elif kind == "mkdir":
            os.rmdir(step[1])
        elif kind == "rename":
            os.rename(step[2], step[1])

    def apply(self) -> None:
        done: list[tuple] = []
        try:
            for step in self.steps:
                self._do(step)
                done.append(step)
        except BaseException:
            for step in reversed(done):
                try:
                    self._undo(step)
                except OSError as exc:  # pragma: no cover - a second failure while undoing; say what is left
                    log.error("could not undo a failed store change (%s %s): %s", step[0], step[-1].name, exc)
            self.discard(restore_mtimes=True)
            raise
        self.discard()
        for d in sorted(self.dirs):
            try:
                _fsync_dir(d)
            except OSError as exc:  # the change is made and visible; only its durability before a power cut is not
                log.warning("store change made, but fsync of %s failed: %s", d.name, exc)

    def discard(self, restore_mtimes: bool = False) -> None:
        for p in self.scratch:
            with contextlib.suppress(OSError):
                os.unlink(p)
        if restore_mtimes:
            for d in reversed(self.created):
                with contextlib.suppress(OSError):
                    os.rmdir(d)
            self.created = []
            # A staged file created and removed again changed its folder's mtime, which generation() reads: put it
            # back, so a change that did not happen does not look like one to pollers.
            for d, st in self.touched.items():
                with contextlib.suppress(OSError):
                    os.utime(d, ns=(st.st_atime_ns, st.st_mtime_ns))


def _open_nofollow(path: Path, label: str | None = None) -> int:
    try:
        return os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise IntegrityError(f"{label or path.name} is a symbolic link; refused") from None
        raise


def _read_json(path: Path, label: str, limit: int = MAX_JSON_BYTES, with_stat: bool = False) -> Any:
    """Read a small JSON file without following links and without trusting its size (``with_stat``: also the
    ``os.stat_result`` of exactly the file that was read)."""
    fd = _open_nofollow(path, label)
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise IntegrityError(f"{label}: {path.name} is not a regular file")
        if st.st_size > limit:
            raise IntegrityError(f"{label}: {path.name} is {st.st_size} bytes (limit {limit})")
        raw = f.read(limit + 1)
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise IntegrityError(f"{label}: {path.name} is not valid JSON ({exc})") from None
    return (data, st) if with_stat else data


def sha256_file(path: Path, label: str | None = None) -> str:
    h = hashlib.sha256()
    fd = _open_nofollow(path, label)
    with os.fdopen(fd, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _dumps(data: Any) -> bytes:
    return (json.dumps(data, indent=2, sort_keys=True) + "\n").encode("utf-8")


# --------------------------------------------------------------------------------------------- read caches


class _FrozenDict(dict):
    """A parsed manifest's objects, shared by every VersionInfo read from one cached parse: changing one in place
    would change what every later reader sees, so it is refused. ``copy.deepcopy`` (and ``thaw``) give plain,
    mutable containers."""

    __slots__ = ()

    def _refuse(self, *args, **kwargs):
        raise TypeError("a store manifest is shared and read-only; copy.deepcopy() it to change it")

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = __ior__ = _refuse  # type: ignore[assignment]

    def __copy__(self):
        return dict(self)

    def __deepcopy__(self, memo):
        return thaw(self)

    def __reduce_ex__(self, protocol):
        return (dict, (thaw(self),))


class _FrozenList(list):
    __slots__ = ()

    def _refuse(self, *args, **kwargs):
        raise TypeError("a store manifest is shared and read-only; copy.deepcopy() it to change it")

    __setitem__ = __delitem__ = append = extend = insert = pop = remove = clear = sort = reverse = _refuse  # type: ignore[assignment]
    __iadd__ = __imul__ = _refuse  # type: ignore[assignment]

    def __copy__(self):
        return list(self)

    def __deepcopy__(self, memo):
        return thaw(self)

    def __reduce_ex__(self, protocol):
        return (list, (thaw(self),))


def _freeze(value: Any) -> Any:
    if isinstance(value, dict):
        d = _FrozenDict()
        for k, v in value.items():
            dict.__setitem__(d, k, _freeze(v))
        return d
    if isinstance(value, list):
        return _FrozenList(_freeze(v) for v in value)
    return value


def thaw(value: Any) -> Any:
    """A plain, mutable deep copy of a (possibly frozen) manifest value."""
    if isinstance(value, dict):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, list):
        return [thaw(v) for v in value]
    return value


def _stat_key(st: os.stat_result) -> tuple:
    # Every write of the store replaces a file by rename, so a changed file has a new inode; size, mtime and ctime
    # also catch an edit in place.
    return (st.st_ino, st.st_dev, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


class _LRU:
    """A small thread-safe least-recently-used map (the service reads the store from several threads)."""

    def __init__(self, size: int):
        self.size = size
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key, default=None):
        with self._lock:
            try:
                self._d.move_to_end(key)
                return self._d[key]
            except KeyError:
                return default

    def put(self, key, value) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)

    def pop(self, key) -> None:
        with self._lock:
            self._d.pop(key, None)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()


# --------------------------------------------------------------------------------------------- records


class VersionInfo(BaseModel):
    """One published version, as read from its manifest."""

    model_config = ConfigDict(frozen=True)

    name: str
    version: str
    created: str
    parent: str | None = None
    aliases: list[str] = Field(default_factory=list)
    files: dict[str, str]
    path: Path
    manifest: dict[str, Any]

    @property
    def ref(self) -> str:
        return f"{self.name}:{self.version}"

    @property
    def weights(self) -> Path:
        return self.path / WEIGHTS_FILE

    @property
    def checkpoint(self) -> dict[str, Any]:
        ckpt = self.manifest.get("checkpoint")
        return ckpt if isinstance(ckpt, dict) else {}


class SensorRecord(BaseModel):
    """A fingertip bound to a model reference, with its own preprocessing overrides."""

    model_config = ConfigDict(extra="forbid")

    id: str
    model: str
    preprocess_overrides: dict[str, Any] = Field(default_factory=dict)
    notes: str = ""
    created: str = Field(default_factory=_utcnow)
    # The model reference this sensor was bound to before a calibration (or a rollback) re-bound it, so a rollback
    # is one call; None = never re-bound that way (a registration with "replace" starts a fresh record).
    previous_model: str | None = None
    # The preprocessing overrides before a calibration changed them (it estimates the skin's rotation): a rollback
    # restores them with ``previous_model``. None = the calibration left them as they were.
    previous_preprocess_overrides: dict[str, Any] | None = None
    # The sensor's no-contact frame, processed and PNG-encoded, base64 (a few hundred bytes at model size):
    # the contact flag and reference-aware models compare against it. None = not captured.
    reference_frame: str | None = None
    # A candidate model reference that a share of this sensor's HTTP frames also runs on, both answers recorded for
    # comparison (the sensor's answers still come from ``model``). None = no canary.
    canary: str | None = None
    canary_share: float = Field(0.0, ge=0.0, le=1.0)


class VerifyResult(BaseModel):
    """One line of :meth:`ModelStore.verify_all`: what was checked and, if it failed, why."""

    subject: str  # "name:version", "name (aliases)" or "sensor <id>"
    ok: bool
    error: str | None = None


# --------------------------------------------------------------------------------------------- the store


class ModelStore:
    """A checkpoint store over a directory. Safe for many reader and writer processes on one filesystem."""

    def __init__(
        self, root: str | os.PathLike | None = None, *, create: bool = True, lock_timeout: float = LOCK_TIMEOUT_SECONDS
    ):
        if root is None:
            root = default_root()
        self.root = Path(root).expanduser().absolute()
        self.lock_timeout = lock_timeout
        self._models = self.root / "models"
        self._sensors = self.root / "sensors"
        self._tmp = self.root / ".tmp"
        self._host = re.sub(r"[^A-Za-z0-9.-]", "_", socket.gethostname()) or "host"
        self._tls = threading.local()
        # Read caches (see "Reading at scale" in docs/store.md): each entry is checked against a stat of its file
        # on every use, so a change by any process is seen at once; only unchanged files are not parsed again.
        self._aliases_cache = _LRU(256)  # aliases.json path -> (stat key, {alias: version})
        self._manifest_cache = _LRU(32)  # manifest.json path -> (stat key, frozen manifest)
        self._info_cache = _LRU(1024)  # (name, version) -> (manifest key, aliases key, VersionInfo)
        self._sensor_cache: dict[str, tuple[tuple, SensorRecord]] = {}
        self._sensor_lock = threading.Lock()
        if create:
            try:
                for d in (self._models, self._sensors, self._tmp):
                    d.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreError(f"cannot create model store at {self.root}: {exc}") from None
        elif not self._models.is_dir():
            raise NotFoundError(f"{self.root} is not a model store (no models/ folder)")
        else:
            for d in (self._sensors, self._tmp):
                with contextlib.suppress(OSError):  # a read-only mount is fine for readers
                    d.mkdir(exist_ok=True)

    def __repr__(self) -> str:
        return f"ModelStore({str(self.root)!r})"

    # ----------------------------------------------------------------------------------------- locking

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Exclusive writer lock (flock on .lock): released by the kernel if the holder dies."""
        depth = getattr(self._tls, "depth", 0)
        if depth:  # re-entrant within one thread
            self._tls.depth = depth + 1
            try:
                yield
            finally:
                self._tls.depth -= 1
            return
        fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            deadline = time.monotonic() + self.lock_timeout
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise ConflictError(
                            f"the model store is locked by another writer for more than {self.lock_timeout:.0f} s"
                        ) from None
                    time.sleep(0.005)
            self._tls.depth = 1
            try:
                yield
            finally:
                self._tls.depth = 0
        finally:
            os.close(fd)  # closing the descriptor drops the flock

    def _tag(self) -> str:
        # host--pid--uuid: lets a cleaner tell a live publish from a crashed one.
        return f"{self._host}--{os.getpid()}--{uuid.uuid4().hex}"

    # ----------------------------------------------------------------------------------------- changes

    @contextlib.contextmanager
    def _change(self, what: str, stage_dir: Path | str | None = None) -> Iterator[_Change]:
        """Under the writers' lock: a :class:`_Change` to stage and apply; ENOSPC / EDQUOT become
        :class:`StoreFullError` and whatever was staged is removed, so a failure changes nothing."""
        with _store_full_on_enospc(what), self._locked():
            change = _Change(self, stage_dir)
            try:
                yield change
            except BaseException:
                change.discard(restore_mtimes=True)
                raise

    def generation(self) -> str:
        """A cheap token that changes whenever anything visible changes (for hot reload by polling)."""
        h = hashlib.blake2b(digest_size=12)
        try:
            h.update((self.root / ".generation").read_bytes())
        except FileNotFoundError:
            pass
        dirs = [self._models, self._sensors]
        with contextlib.suppress(FileNotFoundError):
            dirs += sorted(p for p in self._models.iterdir() if p.is_dir())
        for d in dirs:
            with contextlib.suppress(FileNotFoundError):
                st = os.stat(d)
                h.update(f"{d.name}:{st.st_mtime_ns}:{st.st_ino};".encode())
            with contextlib.suppress(FileNotFoundError, NotADirectoryError):
                st = os.stat(d / ALIASES_FILE)
                h.update(f"a:{st.st_mtime_ns}:{st.st_ino}:{st.st_size};".encode())
        return h.hexdigest()

    # ----------------------------------------------------------------------------------------- stale temp entries

    def _tmp_entry_is_stale(self, entry: Path, max_age_s: float) -> bool:
        try:
            age = time.time() - entry.lstat().st_mtime
        except FileNotFoundError:
            return False
        parts = entry.name.lstrip(".").split("--", 2)  # staged files are ".<host>--<pid>--<uuid>.<n>.<target>..."
        if len(parts) == 3 and parts[0] == self._host and parts[1].isdigit():
            pid = int(parts[1])
            if pid == os.getpid():
                return False  # ours: a publish in another thread of this process
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return True  # owner is dead: a crashed publish
            except PermissionError:
                pass  # alive, owned by another user
        return age > max_age_s

    def clean_tmp(self, max_age_s: float = STALE_TMP_SECONDS) -> list[str]:
        """Delete .tmp entries left by crashed publishes (dead owner on this host, or older than ``max_age_s``)."""
        removed = []
        with contextlib.suppress(FileNotFoundError):
            for entry in sorted(self._tmp.iterdir()):
                if self._tmp_entry_is_stale(entry, max_age_s):
                    try:
                        if entry.is_dir() and not entry.is_symlink():
                            shutil.rmtree(entry)
                        else:
                            entry.unlink()
                        removed.append(entry.name)
                    except FileNotFoundError:
                        pass
                    except OSError as exc:
                        log.warning("could not remove stale %s: %s", entry.name, exc)
        self._clean_staged_beside(max_age_s)
        return removed

    def _clean_staged_beside(self, max_age_s: float) -> None:
        """A publish stages its small files beside their targets (``models/<name>/.<tag>...``, ``.<tag>...generation``
        in the root); a crashed one leaves them there. They are never read; delete those of dead writers."""
        folders = [self.root]
        with contextlib.suppress(FileNotFoundError):
            folders += [p for p in self._models.iterdir() if p.is_dir() and not p.is_symlink()]
        for d in folders:
            with contextlib.suppress(FileNotFoundError, NotADirectoryError):
                for entry in os.scandir(d):
                    staged = (
                        entry.name.startswith(".")
                        and entry.name.count("--") >= 2
                        and entry.name.endswith((".new", ".undo"))
                    )
                    if (
                        staged
                        and entry.is_file(follow_symlinks=False)
                        and self._tmp_entry_is_stale(Path(entry.path), max_age_s)
                    ):
                        with contextlib.suppress(FileNotFoundError):
                            os.unlink(entry.path)
                            log.info("removed a crashed writer's staged file %s", entry.name)

    def pending_tmp(self) -> list[str]:
        with contextlib.suppress(FileNotFoundError):
            return sorted(p.name for p in self._tmp.iterdir())
        return []

    # ----------------------------------------------------------------------------------------- reading

    def _model_dir(self, name: str) -> Path:
        d = self._models / check_name(name, "model name")
        try:
            st = os.lstat(d)
        except FileNotFoundError:
            st = None
        if st is None or not stat.S_ISDIR(st.st_mode):  # lstat: a symbolic link is not a model folder
            raise NotFoundError(f"no model named {name!r} in the store")
        return d

    def _version_numbers(self, model_dir: Path) -> list[str]:
        out = []
        with contextlib.suppress(FileNotFoundError):
            for e in os.scandir(model_dir):
                if _VERSION_RE.fullmatch(e.name) and e.is_dir(follow_symlinks=False):
                    out.append(e.name)
        return sorted(out, key=int)

    def list_models(self) -> list[str]:
        """Names of models with at least one published version."""
        names = []
        with contextlib.suppress(FileNotFoundError):
            for p in self._models.iterdir():
                if _NAME_RE.fullmatch(p.name) and ".." not in p.name and p.is_dir() and self._version_numbers(p):
                    names.append(p.name)
        return sorted(names)

    def aliases(self, name: str) -> dict[str, str]:
        d = self._model_dir(name)
        return self._read_aliases(d, name)

    def _aliases_cached(self, model_dir: Path, name: str) -> tuple[dict[str, str], tuple | None]:
        """The model's aliases (shared: do not change) and the stat key of the aliases.json they came from."""
        path = model_dir / ALIASES_FILE
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return {}, None
        key = _stat_key(st)
        hit = self._aliases_cache.get(str(path))
        if hit is not None and hit[0] == key:
            return hit[1], key
        try:
            data, st = _read_json(path, f"model {name!r}", with_stat=True)
        except FileNotFoundError:
            return {}, None
        if not isinstance(data, dict) or not all(
            isinstance(k, str)
            and isinstance(v, str)
            and _NAME_RE.fullmatch(k)
            and not k.isdigit()
            and _VERSION_RE.fullmatch(v)
            for k, v in data.items()
        ):
            raise IntegrityError(f"model {name!r}: {ALIASES_FILE} is malformed (expected {{alias: version}})")
        data = dict(sorted(data.items()))
        key = _stat_key(st)  # of the file actually read
        self._aliases_cache.put(str(path), (key, data))
        return data, key

    def _read_aliases(self, model_dir: Path, name: str) -> dict[str, str]:
        return dict(self._aliases_cached(model_dir, name)[0])

    def _read_manifest(self, vdir: Path, label: str) -> dict[str, Any]:
        try:
            manifest = _read_json(vdir / MANIFEST_FILE, label)
        except FileNotFoundError:
            raise IntegrityError(f"{label}: {MANIFEST_FILE} is missing") from None
        if not isinstance(manifest, dict):
            raise IntegrityError(f"{label}: {MANIFEST_FILE} is not a JSON object")
        return manifest

    def _manifest_cached(self, vdir: Path, label: str) -> tuple[dict[str, Any], tuple]:
        """The version's manifest, frozen (shared by every reader), and the stat key of the file it was read from;
        parsed again only when that file changes."""
        path = vdir / MANIFEST_FILE
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            raise IntegrityError(f"{label}: {MANIFEST_FILE} is missing") from None
        key = _stat_key(st)
        hit = self._manifest_cache.get(str(path))
        if hit is not None and hit[0] == key:
            return hit[1], key
        try:
            manifest, st = _read_json(path, label, with_stat=True)
        except FileNotFoundError:
            raise IntegrityError(f"{label}: {MANIFEST_FILE} is missing") from None
        if not isinstance(manifest, dict):
            raise IntegrityError(f"{label}: {MANIFEST_FILE} is not a JSON object")
        frozen = _freeze(manifest)
        key = _stat_key(st)
        self._manifest_cache.put(str(path), (key, frozen))
        return frozen, key

    def _version_dir(self, name: str, version: str) -> Path:
        vdir = self._model_dir(name) / version
        try:
            st = os.lstat(vdir)
        except FileNotFoundError:
            st = None
        if st is None or not stat.S_ISDIR(st.st_mode):
            raise NotFoundError(f"model {name!r} has no version {version}")
        return vdir

    def _build_info(
        self, name: str, version: str, vdir: Path, manifest: dict, aliases: dict[str, str], frozen: bool
    ) -> VersionInfo:
        label = f"{name}:{version}"
        files = manifest.get("files")
        if manifest.get("name") != name or str(manifest.get("version")) != version:
            raise IntegrityError(
                f"{label}: manifest says {manifest.get('name')!r}:{manifest.get('version')!r}; it was moved or edited"
            )
        if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
            raise IntegrityError(f"{label}: manifest 'files' must map file names to sha256 digests")
        created = manifest.get("created")
        parent = manifest.get("parent")
        fields = dict(
            name=name,
            version=version,
            created=created if isinstance(created, str) else "",
            parent=parent if isinstance(parent, str) else None,
            aliases=sorted(a for a, v in aliases.items() if v == version),
            files=files,
            path=vdir,
            manifest=manifest,
        )
        if frozen:  # shared between callers: nothing in it may be changed in place
            fields["aliases"] = _FrozenList(fields["aliases"])
            return VersionInfo.model_construct(**fields)
        return VersionInfo(**fields)

    def _version_info(
        self,
        name: str,
        version: str,
        manifest: dict | None = None,
        aliases: dict[str, str] | None = None,
        fresh: bool = False,
    ) -> VersionInfo:
        """``fresh``: read the manifest from disk (verification); else from the cache, as one shared, read-only
        VersionInfo per (name, version) while neither its manifest nor the model's aliases.json changes."""
        vdir = self._version_dir(name, version)
        label = f"{name}:{version}"
        if fresh or manifest is not None:
            if manifest is None:
                manifest = self._read_manifest(vdir, label)
            if aliases is None:
                aliases = self._read_aliases(vdir.parent, name)
            return self._build_info(name, version, vdir, manifest, aliases, frozen=False)
        frozen_manifest, mkey = self._manifest_cached(vdir, label)
        current, akey = self._aliases_cached(vdir.parent, name)
        if aliases is not None and aliases != current:  # a listing's aliases read a moment ago; the file moved on
            return self._build_info(name, version, vdir, frozen_manifest, aliases, frozen=True)
        hit = self._info_cache.get((name, version))
        if hit is not None and hit[0] == mkey and hit[1] == akey:
            return hit[2]
        info = self._build_info(name, version, vdir, frozen_manifest, current, frozen=True)
        self._info_cache.put((name, version), (mkey, akey, info))
        return info

    def versions(self, name: str) -> list[VersionInfo]:
        """All published versions of ``name``, oldest first. A version whose manifest is unreadable is left out
        here (with a warning) and reported by :meth:`verify_all`. A model whose every version was removed is a
        :class:`NotFoundError` saying so. The VersionInfo objects (and their manifests) are shared and read-only."""
        d = self._model_dir(name)
        aliases, _ = self._aliases_cached(d, name)
        numbers = self._version_numbers(d)
        if not numbers:
            raise NotFoundError(self._no_versions(name, d))
        out = []
        for v in numbers:
            try:
                out.append(self._version_info(name, v, aliases=aliases))
            except NotFoundError:
                continue  # removed while listing
            except StoreError as exc:
                log.warning("skipping unreadable version: %s", exc)
        return out

    @staticmethod
    def _no_versions(name: str, model_dir: Path) -> str:
        if (model_dir / LAST_VERSION_FILE).exists():
            return f"model {name!r} has no versions left: every version was removed (publish one to serve it again)"
        return f"model {name!r} has no published versions"

    def _latest_number(self, name: str, model_dir: Path) -> str:
        numbers = self._version_numbers(model_dir)
        if not numbers:
            raise NotFoundError(self._no_versions(name, model_dir))
        return numbers[-1]

    def _resolve_number(self, ref: str) -> tuple[str, str]:
        name, sel = parse_ref(ref)
        d = self._model_dir(name)
        aliases, _ = self._aliases_cached(d, name)
        if sel is None:
            sel = "production" if "production" in aliases else "latest"
        if _VERSION_RE.fullmatch(sel):
            version = sel
        elif sel in aliases:
            version = aliases[sel]
        elif sel == "latest":
            version = self._latest_number(name, d)  # no explicit 'latest' alias: the highest version
        else:
            known = ", ".join(aliases) or "none"
            raise NotFoundError(f"model {name!r} has no alias {sel!r} (aliases: {known})")
        try:
            present = stat.S_ISDIR(os.lstat(d / version).st_mode)
        except FileNotFoundError:
            present = False
        if not present:
            if not self._version_numbers(d):
                raise NotFoundError(self._no_versions(name, d))
            raise NotFoundError(f"{ref!r} refers to version {version} of {name!r}, which does not exist")
        return name, version

    def resolve(self, ref: str) -> VersionInfo:
        """``name`` (production, else latest), ``name:alias`` or ``name:version`` -> that version.

        Costs a few ``stat`` calls when nothing changed: the VersionInfo is cached (per version, checked against
        its manifest's and the aliases' stat on every call) and shared between callers, so treat it, and its
        ``manifest``, as read-only (the manifest's containers refuse changes; ``copy.deepcopy`` gives a plain
        copy)."""
        name, version = self._resolve_number(ref)
        return self._version_info(name, version)

    def resolve_key(self, ref: str) -> tuple[str, str]:
        """``(name, version)`` a reference points at now, without reading the version's manifest."""
        return self._resolve_number(ref)

    def manifest(self, name: str, version: str | int) -> dict[str, Any]:
        """The version's manifest as a plain dict of the caller's own (a deep copy; change it freely)."""
        return thaw(self._version_info(name, check_version(version)).manifest)

    # ----------------------------------------------------------------------------------------- verification

    def verify(self, name: str, version: str | int) -> VersionInfo:
        """Recompute every file's sha256 against the manifest and check the weights are well-formed safetensors.

        Raises :class:`IntegrityError` naming the model, version and file for any discrepancy.
        """
        version = check_version(version)
        d = self._model_dir(name)
        label = f"{name}:{version}"
        vdir = d / version
        try:
            st = os.lstat(vdir)
        except FileNotFoundError:
            raise NotFoundError(f"model {name!r} has no version {version}") from None
        if not stat.S_ISDIR(st.st_mode):
            raise IntegrityError(f"{label}: models/{name}/{version} is not a directory (symbolic link?); refused")
        info = self._version_info(name, version, fresh=True)
        files = info.files
        if not files:
            raise IntegrityError(f"{label}: manifest lists no files")
        for fname, digest in files.items():
            check_file_name(fname, label)
            if not _SHA256_RE.fullmatch(digest):
                raise IntegrityError(f"{label}: manifest digest for {fname} is not a sha256 hex string")
        if WEIGHTS_FILE not in files:
            raise IntegrityError(f"{label}: manifest does not list {WEIGHTS_FILE}")
        present = set(os.listdir(vdir))
        unlisted = sorted(present - set(files) - {MANIFEST_FILE})
        if unlisted:
            raise IntegrityError(f"{label}: files not listed in the manifest: {', '.join(unlisted)}")
        for fname, digest in files.items():
            path = vdir / fname
            try:
                fst = os.lstat(path)
            except FileNotFoundError:
                raise IntegrityError(f"{label}: {fname} is missing") from None
            if not stat.S_ISREG(fst.st_mode):
                raise IntegrityError(f"{label}: {fname} is not a regular file (symbolic link?); refused")
            actual = sha256_file(path, f"{label}: {fname}")
            if actual != digest:
                why = ""
                if fname == WEIGHTS_FILE:
                    try:
                        read_safetensors_header(path, label=f"{label}/{fname}")
                    except IntegrityError as exc:
                        why = f"; {exc}"
                raise IntegrityError(
                    f"{label}: {fname} fails its sha256 check (manifest {digest[:12]}..., file {actual[:12]}..., "
                    f"{fst.st_size} bytes): it was modified, truncated or corrupted{why}"
                )
        read_safetensors_header(vdir / WEIGHTS_FILE, label=f"{label}/{WEIGHTS_FILE}")
        return info

    def weights_path(self, name: str, version: str | int, verify: bool = True) -> Path:
        """Path of the version's model.safetensors, verified first unless ``verify=False``."""
        version = check_version(version)
        info = self.verify(name, version) if verify else self._version_info(name, version)
        return info.weights

    def weights_bytes(self, name: str, version: str | int) -> bytes:
        """The weights read once into memory and checked there (sha256 + header), so the bytes a caller loads with
        ``safetensors.torch.load`` are exactly the bytes that were verified (no check-then-read window)."""
        info = self.verify(name, version)  # also checks the manifest and the rest of the folder
        fd = _open_nofollow(info.weights)
        with os.fdopen(fd, "rb") as f:
            data = f.read()
        if hashlib.sha256(data).hexdigest() != info.files[WEIGHTS_FILE]:
            raise IntegrityError(f"{info.ref}: {WEIGHTS_FILE} changed while being read")
        return data

    def verify_chain(self, name: str, version: str | int) -> None:
        """An adapter version (manifest with an ``adapter`` section, see docs/store.md) needs its parent: the
        parent must exist, be a full checkpoint, and have the weights sha256 the adapter was fitted on."""
        info = self._version_info(name, check_version(version))
        adapter = info.manifest.get("adapter")
        if adapter is None:
            return
        label = info.ref
        if not isinstance(adapter, dict) or not info.parent:
            raise IntegrityError(f"{label}: an adapter version must name its parent (manifest 'parent' and 'adapter')")
        pname, _, pversion = info.parent.partition(":")
        try:
            pinfo = self._version_info(pname, check_version(pversion))
        except StoreError as exc:
            raise IntegrityError(f"{label}: its parent {info.parent} is missing: {exc}") from None
        if isinstance(pinfo.manifest.get("adapter"), dict):
            raise IntegrityError(f"{label}: its parent {info.parent} is itself an adapter")
        recorded, actual = adapter.get("parent_sha256"), pinfo.files.get(WEIGHTS_FILE)
        if recorded != actual:
            raise IntegrityError(
                f"{label}: its parent {info.parent} has weights sha256 {str(actual)[:12]}..., but the adapter "
                f"records {str(recorded)[:12]}...: it was fitted on other weights"
            )

    def children_of(self, name: str, version: str | int) -> list[str]:
        """Adapter versions (``name:version``) whose parent is ``name:version``."""
        ref = f"{check_name(name, 'model name')}:{check_version(version)}"
        out = []
        with contextlib.suppress(FileNotFoundError):
            for d in sorted(p for p in self._models.iterdir() if p.is_dir() and not p.is_symlink()):
                for v in self._version_numbers(d):
                    try:
                        m, _ = self._manifest_cached(d / v, f"{d.name}:{v}")
                    except StoreError:
                        continue
                    if m.get("parent") == ref and isinstance(m.get("adapter"), dict):
                        out.append(f"{d.name}:{v}")
        return out

    def verify_all(self, fix: bool = False) -> list[VerifyResult]:
        """Verify every version of every model, every alias and every sensor record."""
        results: list[VerifyResult] = []
        if fix:
            self.clean_tmp()
        model_dirs: list[Path] = []
        with contextlib.suppress(FileNotFoundError):
            model_dirs = sorted(p for p in self._models.iterdir() if p.is_dir())
        for d in model_dirs:
            name = d.name
            try:
                check_name(name, "model name")
            except StoreError as exc:
                results.append(VerifyResult(subject=f"models/{name}", ok=False, error=str(exc)))
                continue
            numbers = self._version_numbers(d)
            for v in numbers:
                try:
                    self.verify(name, v)
                    self.verify_chain(name, v)
                    results.append(VerifyResult(subject=f"{name}:{v}", ok=True))
                except StoreError as exc:
                    results.append(VerifyResult(subject=f"{name}:{v}", ok=False, error=str(exc)))
            try:
                dangling = [f"{a} -> {v}" for a, v in self._read_aliases(d, name).items() if v not in numbers]
                results.append(
                    VerifyResult(
                        subject=f"{name} (aliases)",
                        ok=not dangling,
                        error=f"aliases point at missing versions: {', '.join(dangling)}" if dangling else None,
                    )
                )
            except StoreError as exc:
                results.append(VerifyResult(subject=f"{name} (aliases)", ok=False, error=str(exc)))
        for path in sorted(self._sensors.glob("*.json")):
            sid = path.stem
            try:
                rec = self.get_sensor(sid)
                self._resolve_number(rec.model)
                results.append(VerifyResult(subject=f"sensor {sid}", ok=True))
            except StoreError as exc:
                results.append(VerifyResult(subject=f"sensor {sid}", ok=False, error=str(exc)))
        return results

    # ----------------------------------------------------------------------------------------- publishing

    def _canonical_parent(self, name: str, parent: str) -> str:
        ref = f"{name}:{parent}" if _VERSION_RE.fullmatch(str(parent)) else str(parent)
        try:
            pname, pversion = self._resolve_number(ref)
        except StoreError as exc:
            raise StoreError(f"parent {parent!r} of {name!r}: {exc}") from None
        return f"{pname}:{pversion}"

    def _copy_weights(self, weights: str | os.PathLike | bytes | bytearray | memoryview, dst: Path) -> str:
        h = hashlib.sha256()
        if not isinstance(weights, (bytes, bytearray, memoryview)):
            src = Path(weights)
            try:
                st = os.stat(src)
            except FileNotFoundError:
                raise NotFoundError(f"weights file {src.name} does not exist") from None
            if not stat.S_ISREG(st.st_mode):
                raise IntegrityError(f"weights {src.name} is not a regular file")
        fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        try:
            if isinstance(weights, (bytes, bytearray, memoryview)):
                h.update(weights)
                _write_all(fd, weights)
            else:
                with open(src, "rb") as f:
                    while chunk := f.read(_CHUNK):
                        h.update(chunk)
                        _write_all(fd, chunk)
            os.fsync(fd)
        finally:
            os.close(fd)
        return h.hexdigest()

    def _check_incoming_files(self, name: str, files: Any, digest: str) -> None:
        label = f"publish of {name!r}"
        if files is None:
            return
        if not isinstance(files, dict):
            raise IntegrityError(f"{label}: manifest 'files' must be an object")
        for fname, expected in files.items():
            check_file_name(fname, label)
            if fname != WEIGHTS_FILE:
                raise IntegrityError(f"{label}: manifest lists {fname!r}, which is not part of this publish")
            if isinstance(expected, str) and expected.lower() != digest:
                raise IntegrityError(
                    f"{label}: {WEIGHTS_FILE} does not match the sha256 its manifest records "
                    f"({expected[:12]}... vs {digest[:12]}...)"
                )

    def _next_version(self, model_dir: Path) -> str:
        numbers = [int(v) for v in self._version_numbers(model_dir)]
        with contextlib.suppress(FileNotFoundError, ValueError):
            numbers.append(int((model_dir / LAST_VERSION_FILE).read_text().strip()))
        return str(max(numbers, default=0) + 1)

    def publish(
        self,
        name: str,
        weights: str | os.PathLike | bytes,
        manifest: dict[str, Any],
        parent: str | None = None,
        aliases: Iterable[str] = ("latest",),
        validate: Callable[[Path, dict[str, Any]], None] | None = None,
        bind: Callable[[str], SensorRecord] | None = None,
    ) -> VersionInfo:
        """Publish a new immutable version of ``name`` atomically and point ``aliases`` at it.

        ``weights`` is a path to a safetensors file or its bytes; ``manifest`` the checkpoint's manifest (with its
        ``checkpoint`` section). ``validate(tmp_weights_path, manifest)`` may raise to refuse the checkpoint; it runs
        on the store's private copy before the version becomes visible. ``parent`` is a version number of the same
        model or any reference in the store, recorded as ``name:version``.

        ``bind(ref)``: the sensor record to save in the same change, given the new version's ``name:version`` (a
        calibration binds its sensor to the adapter it publishes): the version and the binding are made together or,
        on any failure, neither.
        """
        check_name(name, "model name")
        aliases = tuple(check_alias(a) for a in aliases)
        if not isinstance(manifest, dict):
            raise InvalidReferenceError(f"publish of {name!r}: manifest must be a JSON object")
        if not isinstance(manifest.get("checkpoint"), dict):
            raise IntegrityError(f"publish of {name!r}: manifest has no 'checkpoint' section")
        try:
            body = json.loads(json.dumps(manifest))  # a deep, JSON-only copy
        except (TypeError, ValueError) as exc:
            raise InvalidReferenceError(f"publish of {name!r}: manifest is not JSON-serialisable ({exc})") from None
        parent_ref = self._canonical_parent(name, parent) if parent is not None else None
        self.clean_tmp()

        what = f"publish of {name!r}"
        work = self._tmp / self._tag()
        try:
            with _store_full_on_enospc(what):
                os.mkdir(work)
                weights_tmp = work / WEIGHTS_FILE
                digest = self._copy_weights(weights, weights_tmp)
            _crash_point("copied")
            self._check_incoming_files(name, body.get("files"), digest)
            read_safetensors_header(weights_tmp, label=f"publish of {name!r}: {WEIGHTS_FILE}")
            for key in _RESERVED_KEYS:
                body.pop(key, None)
            full = {"name": name, "created": _utcnow(), "parent": parent_ref, "files": {WEIGHTS_FILE: digest}, **body}
            if validate is not None:
                try:
                    validate(weights_tmp, copy.deepcopy(full))
                except StoreError:
                    raise
                except Exception as exc:  # the validator's own reason, e.g. a tensor shape mismatch
                    raise IntegrityError(f"publish of {name!r} refused by validation: {exc}") from exc
            _crash_point("validated")

            # The small files are staged beside their targets (not in .tmp/): once the version folder has left
            # .tmp/, a crash leaves nothing there (see the crash table in docs/store.md).
            with self._change(what, stage_dir="beside") as change:
                _crash_point("locked")
                model_dir = self._models / name
                if not model_dir.is_dir():
                    change.new_dir(model_dir)
                version = self._next_version(model_dir)
                full["version"] = version
                mpath = work / MANIFEST_FILE
                _write_new_file(mpath, _dumps(full))
                for p in (weights_tmp, mpath):
                    os.chmod(p, 0o444)  # published versions are immutable
                _fsync_dir(work)
                target = model_dir / version
                if os.path.lexists(target):  # cannot happen under the lock; refuse rather than overwrite
                    raise ConflictError(f"{name}:{version} already exists")
                # High-water mark first: a crash before the rename then only skips a number, never reuses one.
                change.write(model_dir / LAST_VERSION_FILE, f"{version}\n".encode())
                change.mark("manifest")
                change.rename_dir(work, target)
                change.mark("renamed")
                if aliases:
                    current = self._read_aliases(model_dir, name)
                    current.update({a: version for a in aliases})
                    change.write(model_dir / ALIASES_FILE, _dumps(dict(sorted(current.items()))))
                change.mark("aliased")
                if bind is not None:
                    record = bind(f"{name}:{version}")
                    if not isinstance(record, SensorRecord):
                        record = SensorRecord.model_validate(record)
                    self._check_sensor(record)
                    if record.model != f"{name}:{version}":
                        self._resolve_number(record.model)
                    change.write(self._sensor_path(record.id), _dumps(record.model_dump(mode="json")))
                change.bump_generation()
                change.apply()
        except BaseException:
            if work.exists():
                shutil.rmtree(work, ignore_errors=True)
            raise
        log.info("published %s:%s (%s)", name, version, digest[:12])
        return self._version_info(name, version)

    # ----------------------------------------------------------------------------------------- aliases

    def set_alias(self, name: str, alias: str, version: str | int) -> None:
        check_alias(alias)
        version = check_version(version)
        with self._change(f"moving alias {name}:{alias}") as change:
            d = self._model_dir(name)
            if not (d / version).is_dir():
                raise NotFoundError(f"model {name!r} has no version {version}")
            current = self._read_aliases(d, name)
            current[alias] = version
            change.write(d / ALIASES_FILE, _dumps(dict(sorted(current.items()))))
            change.bump_generation()
            change.apply()

    def remove_alias(self, name: str, alias: str) -> None:
        check_alias(alias)
        with self._change(f"removing alias {name}:{alias}") as change:
            d = self._model_dir(name)
            current = self._read_aliases(d, name)
            if alias not in current:
                raise NotFoundError(f"model {name!r} has no alias {alias!r}")
            del current[alias]
            change.write(d / ALIASES_FILE, _dumps(current))
            change.bump_generation()
            change.apply()

    # ----------------------------------------------------------------------------------------- removal

    def users_of(self, name: str, version: str | int) -> tuple[list[str], list[str]]:
        """(aliases, sensor ids) that currently point at ``name:version``."""
        version = check_version(version)
        d = self._model_dir(name)
        aliases = sorted(a for a, v in self._read_aliases(d, name).items() if v == version)
        sensors = []
        for rec in self.list_sensors():
            try:
                if self._resolve_number(rec.model) == (name, version):
                    sensors.append(rec.id)
            except StoreError:
                continue
        return aliases, sensors

    def remove(self, name: str, version: str | int, force: bool = False) -> None:
        """Delete a version. Refused while an alias or a sensor points at it, unless ``force`` (which also drops
        the aliases pointing at it; such sensors then follow their reference to whatever it resolves to next)."""
        version = check_version(version)
        with self._change(f"removing {name}:{version}") as change:
            d = self._model_dir(name)
            vdir = d / version
            if not vdir.is_dir():
                raise NotFoundError(f"model {name!r} has no version {version}")
            children = self.children_of(name, version)
            if children:
                # Not even with force: the adapters would be left with nothing to apply to.
                raise ConflictError(
                    f"{name}:{version} is the parent of adapter version(s) {', '.join(children)}; remove them first"
                )
            aliases, sensors = self.users_of(name, version)
            if (aliases or sensors) and not force:
                users = [f"alias {a}" for a in aliases] + [f"sensor {s}" for s in sensors]
                raise ConflictError(f"{name}:{version} is in use by {', '.join(users)}; move them first or use force")
            if aliases:
                # Aliases first: a crash before the rename leaves a version no alias points at, never a dangling alias.
                current = {a: v for a, v in self._read_aliases(d, name).items() if v != version}
                change.write(d / ALIASES_FILE, _dumps(current))
            trash = self._tmp / f"{self._tag()}.rm"
            # An empty folder in its place now: renaming the version onto it then needs no new space.
            change.new_dir(trash)
            change.rename_dir(vdir, trash)  # atomic: readers see the whole version or none of it
            change.bump_generation()
            change.apply()
        shutil.rmtree(trash, ignore_errors=True)

    # ----------------------------------------------------------------------------------------- sensors

    def _sensor_path(self, sensor_id: str) -> Path:
        return self._sensors / f"{check_name(sensor_id, 'sensor id')}.json"

    def _check_sensor(self, record: SensorRecord) -> None:
        self._sensor_path(record.id)
        parse_ref(record.model)
        if record.preprocess_overrides:
            from tactile.preprocess import OverrideError, validate_overrides  # imported lazily (pulls in OpenCV)

            try:
                validate_overrides(record.preprocess_overrides)
            except OverrideError as exc:
                raise InvalidReferenceError(f"sensor {record.id!r}: {exc}") from None

    def put_sensor(self, record: SensorRecord, *, replace: bool = True) -> SensorRecord:
        """Create or replace a sensor record; its model reference must resolve now. ``replace=False``: create only,
        :class:`ConflictError` if the sensor exists (checked under the writers' lock, so two creators cannot both
        succeed)."""
        if not isinstance(record, SensorRecord):
            record = SensorRecord.model_validate(record)
        path = self._sensor_path(record.id)
        self._check_sensor(record)
        with self._change(f"saving sensor {record.id!r}") as change:
            if not replace and os.path.lexists(path):
                raise ConflictError(f"sensor {record.id!r} exists; delete it first or replace it")
            self._resolve_number(record.model)
            if record.canary is not None:
                self._resolve_number(record.canary)
            change.write(path, _dumps(record.model_dump(mode="json")))
            change.bump_generation()
            change.apply()
        self._forget_sensor(record.id)
        return record

    def get_sensor(self, sensor_id: str) -> SensorRecord:
        """The sensor's record (the caller's own copy). Parsed again only when its file changed."""
        return self._sensor_record(sensor_id, self._sensor_path(sensor_id)).model_copy(deep=True)

    def _sensor_record(self, sensor_id: str, path: Path, st: os.stat_result | None = None) -> SensorRecord:
        if st is None:
            try:
                st = os.lstat(path)
            except FileNotFoundError:
                raise NotFoundError(f"no sensor {sensor_id!r} in the store") from None
        hit = self._sensor_cache.get(sensor_id)
        if hit is not None and stat.S_ISREG(st.st_mode) and hit[0] == _stat_key(st):
            return hit[1]
        try:
            data, st = _read_json(path, f"sensor {sensor_id!r}", with_stat=True)
        except FileNotFoundError:
            raise NotFoundError(f"no sensor {sensor_id!r} in the store") from None
        try:
            rec = SensorRecord.model_validate(data)
        except ValueError as exc:
            raise IntegrityError(f"sensor {sensor_id!r}: record is malformed: {exc}") from None
        if rec.id != sensor_id:
            raise IntegrityError(f"sensor {sensor_id!r}: record names itself {rec.id!r}")
        with self._sensor_lock:
            self._sensor_cache[sensor_id] = (_stat_key(st), rec)
        return rec

    def _forget_sensor(self, sensor_id: str) -> None:
        with self._sensor_lock:
            self._sensor_cache.pop(sensor_id, None)

    def sensor_ids(self) -> list[str]:
        """Every sensor id with a record, sorted; one directory listing, no record is read."""
        ids = []
        with contextlib.suppress(FileNotFoundError):
            with os.scandir(self._sensors) as it:
                for e in it:
                    sid, ext = e.name[:-5], e.name[-5:]
                    if ext == ".json" and _NAME_RE.fullmatch(sid) and ".." not in sid:
                        ids.append(sid)
        return sorted(ids)

    def sensor_count(self) -> int:
        """How many sensor records there are (one directory listing)."""
        return len(self.sensor_ids())

    def list_sensors(self, offset: int = 0, limit: int | None = None) -> list[SensorRecord]:
        """Readable sensor records by id (``offset``/``limit``: that page of the sorted ids, and only its records
        are read); a malformed one is skipped with a warning (verify_all reports it).

        Costs one ``stat`` per record when nothing changed: parsed records are cached per instance and re-read only
        when their file's inode, size, mtime or ctime changes. Each call returns the caller's own copies."""
        ids = self.sensor_ids()
        whole = offset <= 0 and limit is None
        page = ids[max(0, offset) :] if limit is None else ids[max(0, offset) : max(0, offset) + max(0, limit)]
        out = []
        for sid in page:
            try:
                out.append(self._sensor_record(sid, self._sensors / f"{sid}.json").model_copy(deep=True))
            except NotFoundError:
                continue
            except StoreError as exc:
                log.warning("skipping sensor record: %s", exc)
        if whole:  # drop what was deleted (by any process) from the cache
            with self._sensor_lock:
                for sid in self._sensor_cache.keys() - set(ids):
                    del self._sensor_cache[sid]
        return out

    def delete_sensor(self, sensor_id: str) -> None:
        path = self._sensor_path(sensor_id)
        with self._change(f"deleting sensor {sensor_id!r}") as change:
            if not os.path.lexists(path):
                raise NotFoundError(f"no sensor {sensor_id!r} in the store")
            change.remove_file(path)
            change.bump_generation()
            change.apply()
        self._forget_sensor(sensor_id)
