"""The registry: which model versions are loaded, which sensor uses which, and hot reload from the store.

What is served is decided by the store alone: every model's ``serve_aliases`` (production and latest by default, and
the model's default reference: production if set, else latest) plus whatever each registered sensor's reference
points at. The registry polls ``store.generation()``; when it changes it resolves everything again, loads and warms
the versions it does not have yet *beside* the ones serving, and swaps in a new immutable :class:`Snapshot` in one
assignment. A version that fails to load (hash mismatch, bad tensors, anything) is reported — structured log, the
``tactile_reload_failures`` counter and ``last_error`` in the models API — and whatever served before keeps serving.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from service.batcher import Batcher
from service.errors import ApiError, not_found, unavailable
from service.logs import get_logger
from service.metrics import Metrics
from service.settings import Settings
from service.workers import background_executor, cancel_and_wait

log = get_logger("registry")

Key = tuple[str, str]  # (model name, version)
# A read of every reference is a few dozen small files; a writer would have to change the store this many times
# within consecutive reads to make the service accept a mixed one (and then only until the next poll).
_CONSISTENT_READ_TRIES = 5


def label(key: Key) -> str:
    return f"{key[0]}:{key[1]}"


@dataclass
class LoadedModel:
    name: str
    version: str
    predictor: Any  # tactile.predictor.Predictor
    batcher: Batcher
    manifest: dict
    loaded_at: float
    load_seconds: float

    @property
    def key(self) -> Key:
        return (self.name, self.version)

    @property
    def label(self) -> str:
        return label(self.key)


@dataclass(frozen=True)
class Route:
    """Where frames of one request go: a loaded model version, and the sensor whose preprocessing applies."""

    model: LoadedModel
    sensor: str | None = None
    overrides: dict | None = None
    reference_frame: str | None = None  # the sensor's no-contact frame (base64 PNG, processed), for the contact flag


@dataclass(frozen=True)
class SensorState:
    id: str
    ref: str  # the reference the sensor was registered with, e.g. "default:production"
    record: Any  # model_store.SensorRecord
    wanted: Key | None  # what the reference resolves to in the store now
    serving: Key | None  # what actually serves it (the previous version while a new one failed to load)
    error: str | None = None

    @property
    def status(self) -> str:
        if self.wanted is None:
            return "unresolvable"
        if self.serving is not None:
            return "ready"
        return "failed" if self.error else "loading"


@dataclass(frozen=True)
class Snapshot:
    generation: Any = None
    models: dict[Key, LoadedModel] = field(default_factory=dict)
    refs: dict[str, Key] = field(default_factory=dict)  # served reference -> loaded version
    wanted_refs: dict[str, Key] = field(default_factory=dict)  # reference -> what the store says now
    sensors: dict[str, SensorState] = field(default_factory=dict)
    failures: dict[Key, dict] = field(default_factory=dict)  # versions wanted but failing to load


class Registry:
    def __init__(self, store, settings: Settings, metrics: Metrics):
        self.store = store
        self.settings = settings
        self.metrics = metrics
        self._snapshot = Snapshot()
        self._initial_done = False
        self._initial_error: str | None = None
        self._loading: set[Key] = set()
        self._reload_lock = asyncio.Lock()
        self._poke = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._retiring: set[asyncio.Task] = set()
        # Loading a new version (read, sha256, deserialise, warm up) runs at a lower OS priority, so streams keep
        # their latency while the store changes under them.
        self._loader = background_executor(2, "model-loader")
        self.started_at = time.perf_counter()
        self.ready_after_s: float | None = None

    # ---- life cycle -------------------------------------------------------------------------------------------

    def start(self, seed=None) -> None:
        """Begin loading in the background (``seed``: a blocking callable run first, e.g. seeding an empty store)."""
        self.started_at = time.perf_counter()
        self._task = asyncio.get_running_loop().create_task(self._main(seed), name="registry")

    async def _main(self, seed) -> None:
        if seed is not None:
            try:
                await asyncio.to_thread(seed)
            except Exception as e:
                self._initial_error = f"seeding the store failed: {e}"
                log.exception("seeding the store failed", extra={"error": str(e)})
        try:
            await self.reload(force=True)
        except Exception as e:
            self._initial_error = f"initial load failed: {e}"
            log.exception("initial load failed", extra={"error": str(e)})
        self._initial_done = True
        self.ready_after_s = time.perf_counter() - self.started_at
        log.info(
            "registry ready",
            extra={"models": sorted(label(k) for k in self._snapshot.models), "seconds": round(self.ready_after_s, 3)},
        )
        while True:
            try:
                async with asyncio.timeout(self.settings.reload_poll_s):
                    await self._poke.wait()
            except TimeoutError:
                pass
            self._poke.clear()
            try:
                await self.reload()
            except Exception as e:  # the store may be briefly unreadable (e.g. a volume remount): try again next poll
                log.exception("reload failed", extra={"error": str(e)})

    def poke(self) -> None:
        """Reload now instead of at the next poll (after a change made through the API)."""
        self._poke.set()

    async def stop(self) -> None:
        await cancel_and_wait(self._task)
        for t in list(self._retiring):
            t.cancel()
        for m in self._snapshot.models.values():
            await m.batcher.close()
        self._snapshot = Snapshot()
        self._loader.shutdown(wait=False, cancel_futures=True)

    # ---- state ----------------------------------------------------------------------------------------------

    @property
    def snapshot(self) -> Snapshot:
        return self._snapshot

    @property
    def ready(self) -> bool:
        """Ready once the first load has finished: every version served then is loaded and warmed.

        Versions that failed to load are not served (they are reported, see ``failures``), so they do not hold
        readiness back; a store that has models but could load none of them is not ready, and neither is a
        service whose seeding failed, until something is published and loaded.
        """
        if not self._initial_done:
            return False
        snap = self._snapshot
        if snap.models:
            return True
        # Nothing loaded: ready only if there is nothing to load and start-up did not fail (e.g. seeding).
        return not snap.wanted_refs and self._initial_error is None

    @property
    def initial_error(self) -> str | None:
        return self._initial_error

    def loading(self) -> set[Key]:
        return set(self._loading)

    # ---- routing --------------------------------------------------------------------------------------------

    async def route_for_sensor(self, sensor_id: str) -> Route:
        snap = self._snapshot
        state = snap.sensors.get(sensor_id)
        if state is None or state.serving is None:
            await self._explain_missing_sensor(sensor_id, state)
        model = snap.models[state.serving]
        return Route(model=model, sensor=sensor_id, overrides=dict(state.record.preprocess_overrides or {}) or None,
                     reference_frame=state.record.reference_frame)

    async def _explain_missing_sensor(self, sensor_id: str, state: SensorState | None):
        retry = self.settings.retry_after_s
        if state is None:
            # Registered a moment ago (the next reload will load it) or unknown: ask the store.
            try:
                record = await asyncio.to_thread(self.store.get_sensor, sensor_id)
            except Exception as e:
                from model_store.errors import InvalidReferenceError, NotFoundError

                if isinstance(e, InvalidReferenceError):
                    raise ApiError(400, str(e), code="invalid_reference") from None
                if isinstance(e, NotFoundError):
                    raise not_found(f"unknown sensor {sensor_id!r}; see GET /v1/sensors") from None
                raise
            if record is None:
                raise not_found(f"unknown sensor {sensor_id!r}; see GET /v1/sensors")
            raise unavailable(f"sensor {sensor_id!r} was just registered; its model is loading", retry, code="loading")
        if state.wanted is None:
            raise ApiError(
                409, f"sensor {sensor_id!r} uses model {state.ref!r}, which is not in the store: {state.error}", code="unresolvable"
            )
        if state.error:
            raise unavailable(f"sensor {sensor_id!r}: its model failed to load: {state.error}", retry, code="model_failed")
        raise unavailable(f"sensor {sensor_id!r}: model {label(state.wanted)} is loading", retry, code="loading")

    async def route_for_model(self, name: str, version: str | None = None) -> Route:
        """A model by name (its default reference) or by explicit version, with its checkpoint's own preprocessing."""
        snap = self._snapshot
        retry = self.settings.retry_after_s
        if version is None:
            key = snap.refs.get(name)
            if key is not None:
                return Route(model=snap.models[key])
            if name in snap.wanted_refs:
                wanted = snap.wanted_refs[name]
                if wanted in snap.failures:
                    raise unavailable(f"model {name} failed to load: {snap.failures[wanted]['message']}", retry, code="model_failed")
                raise unavailable(f"model {name} is loading", retry, code="loading")
        else:
            key = (name, version)
            if key in snap.models:
                return Route(model=snap.models[key])
            if key in snap.failures:
                raise unavailable(f"model {label(key)} failed to load: {snap.failures[key]['message']}", retry, code="model_failed")
        await self._explain_missing_model(name, version)

    async def _explain_missing_model(self, name: str, version: str | None):
        from model_store.errors import StoreError

        try:
            versions = await asyncio.to_thread(self.store.versions, name)
        except StoreError as e:
            from service.errors import store_error

            raise store_error(e) from None
        if not versions:
            raise not_found(f"unknown model {name!r}; see GET /v1/models")
        if version is not None and version not in [v.version for v in versions]:
            raise not_found(f"model {name!r} has no version {version!r}")
        if not self._initial_done or (name, version) in self._loading:
            raise unavailable(f"model {name} is loading", self.settings.retry_after_s, code="loading")
        if version is not None:
            raise not_found(
                f"model {name} version {version} is in the store but not served; point an alias or a sensor at it"
            )
        raise unavailable(f"model {name} is loading", self.settings.retry_after_s, code="loading")

    # ---- reload ---------------------------------------------------------------------------------------------

    def _desired(self) -> tuple[str, dict[str, Key], list[tuple[Any, Key | None, str | None]]]:
        """Resolve every reference the service should serve in one state of the store (blocking).

        The references are read one file at a time, so a writer moving an alias in between would give a mix of
        two states (one reference on the old version, one on the new). The read is repeated until the store's
        generation is the same before and after it; the generation returned is the state that was read.
        """
        for _ in range(_CONSISTENT_READ_TRIES):
            before = self.store.generation()
            refs, sensors = self._resolve_all()
            if self.store.generation() == before:
                break
        # After the tries (a writer changing the store non-stop) the last, possibly mixed, read is used: it is
        # labelled with the generation read before it, which has since changed, so the next poll reads again.
        return before, refs, sensors

    def _resolve_all(self) -> tuple[dict[str, Key], list[tuple[Any, Key | None, str | None]]]:
        store = self.store
        refs: dict[str, Key] = {}
        for name in _model_names(store.list_models()):
            try:
                info = store.resolve(name)
                refs[name] = (info.name, str(info.version))
                aliases = store.aliases(name)
            except Exception as e:
                log.warning("cannot resolve model", extra={"model": name, "error": str(e)})
                continue
            for alias in self.settings.serve_aliases:
                if alias in aliases:
                    refs[f"{name}:{alias}"] = (name, str(aliases[alias]))
        sensors = []
        for rec in store.list_sensors():
            try:
                info = store.resolve(rec.model)
                sensors.append((rec, (info.name, str(info.version)), None))
            except Exception as e:
                sensors.append((rec, None, str(e)))
        return refs, sensors

    async def reload(self, force: bool = False) -> bool:
        """Bring the loaded set in line with the store; True when a new snapshot was swapped in."""
        async with self._reload_lock:
            generation = await asyncio.to_thread(self.store.generation)
            old = self._snapshot
            if not force and generation == old.generation:
                return False
            generation, wanted_refs, sensor_rows = await asyncio.to_thread(self._desired)
            needed: list[Key] = list(dict.fromkeys([*wanted_refs.values(), *(k for _, k, _ in sensor_rows if k)]))

            models: dict[Key, LoadedModel] = {}
            failures: dict[Key, dict] = {}
            for key in needed:
                if key in old.models:
                    models[key] = old.models[key]
                    continue
                try:
                    models[key] = await self._load(key)
                except Exception as e:
                    failures[key] = self._report_failure(key, e)

            # A reference whose new version failed keeps the version it had, if that one is still loaded.
            refs: dict[str, Key] = {}
            for ref, key in wanted_refs.items():
                if key in models:
                    refs[ref] = key
                elif ref in old.refs and old.refs[ref] in old.models:
                    refs[ref] = old.refs[ref]
                    models.setdefault(refs[ref], old.models[refs[ref]])
            sensors: dict[str, SensorState] = {}
            for rec, key, err in sensor_rows:
                prev = old.sensors.get(rec.id)
                serving = None
                error = err
                if key is not None and key in models:
                    serving = key
                else:
                    if key is not None and key in failures:
                        error = f"version {key[1]} of {key[0]} failed to load: {failures[key]['message']}"
                    # The previous version keeps serving this sensor while its new one cannot load.
                    if prev is not None and prev.serving in old.models and prev.ref == rec.model:
                        serving = prev.serving
                        models.setdefault(serving, old.models[serving])
                sensors[rec.id] = SensorState(rec.id, rec.model, rec, key, serving, error)

            new = Snapshot(generation, models, refs, wanted_refs, sensors, failures)
            self._snapshot = new  # the atomic swap: readers see the old or the new snapshot, never a mix
            self.metrics.reloads.inc()
            for key in old.models.keys() - models.keys():
                try:
                    self.metrics.loaded.remove(*key)
                except KeyError:
                    pass
                self._retire(old.models[key])
            for key in models:
                self.metrics.loaded.labels(*key).set(1)
            changed = old.models.keys() != models.keys() or old.refs != refs
            if changed or failures:
                log.info(
                    "registry reloaded",
                    extra={
                        "generation": str(generation),
                        "models": sorted(label(k) for k in models),
                        "refs": {r: label(k) for r, k in sorted(refs.items())},
                        "failed": sorted(label(k) for k in failures),
                    },
                )
            return True

    def _report_failure(self, key: Key, e: Exception) -> dict:
        message = f"{type(e).__name__}: {e}" if not str(e) else str(e)
        self.metrics.reload_failures.labels(key[0]).inc()
        log.error(
            "model load failed; the previous version (if any) keeps serving",
            extra={"model": key[0], "version": key[1], "error": message},
        )
        return {"version": key[1], "message": message, "at": time.time()}

    def _load_blocking(self, key: Key):
        from tactile.predictor import Predictor

        name, version = key
        t0 = time.perf_counter()
        import torch

        torch.set_num_threads(self.settings.torch_threads)  # process-wide; the same value for every model
        # The bytes are read once and verified in memory (sha256 + header): what is loaded is what was checked,
        # even if the file were swapped between the check and the load.
        # A calibration adapter is its parent with the adapter applied and merged (tactile.calibration).
        from tactile.calibration import load_version

        model, meta, manifest = load_version(self.store, name, version)
        predictor = Predictor(model, meta, precision=self.settings.precision,
                              channels_last=self.settings.channels_last, compile=self.settings.compile)
        predictor.warmup()
        return predictor, manifest, time.perf_counter() - t0

    async def _load(self, key: Key) -> LoadedModel:
        self._loading.add(key)
        try:
            predictor, manifest, seconds = await asyncio.get_running_loop().run_in_executor(self._loader, self._load_blocking, key)
        finally:
            self._loading.discard(key)
        batcher = Batcher(
            label(key),
            predictor.serve_processed,  # targets and each frame's embedding distance, in one model call
            max_batch_size=self.settings.max_batch_size,
            max_wait_s=self.settings.max_batch_wait_ms / 1000.0,
            queue_size=self.settings.queue_size,
            stream_budget_s=self.settings.stream_batch_budget_ms / 1000.0,
            metrics=self.metrics,
        )
        batcher.start()
        log.info("model loaded and warmed", extra={"model": key[0], "version": key[1], "seconds": round(seconds, 3)})
        return LoadedModel(key[0], key[1], predictor, batcher, manifest, time.time(), seconds)

    def _retire(self, model: LoadedModel) -> None:
        """Unload a replaced version after a grace period, so requests already routed to it finish."""

        async def later():
            await asyncio.sleep(self.settings.unload_grace_s)
            await model.batcher.close()
            log.info("model unloaded", extra={"model": model.name, "version": model.version})

        t = asyncio.get_running_loop().create_task(later())
        self._retiring.add(t)
        t.add_done_callback(self._retiring.discard)

    # ---- helpers for the API ------------------------------------------------------------------------------

    async def predictor_for(self, name: str, version: str):
        """The predictor of a version: the loaded one, or a freshly verified load (e.g. for a shift score)."""
        m = self._snapshot.models.get((name, version))
        if m is not None:
            return m.predictor
        predictor, _, _ = await asyncio.get_running_loop().run_in_executor(self._loader, self._load_blocking, (name, version))
        return predictor

    def model_state(self, name: str) -> dict:
        snap = self._snapshot
        loaded = []
        for key, m in sorted(snap.models.items(), key=lambda kv: _version_sort(kv[0][1])):
            if key[0] != name:
                continue
            refs = sorted(r for r, k in snap.refs.items() if k == key)
            users = sorted(s.id for s in snap.sensors.values() if s.serving == key)
            loaded.append(
                {"version": key[1], "refs": refs, "sensors": users, "loaded_at": m.loaded_at, "load_seconds": round(m.load_seconds, 3)}
            )
        failures = [f for k, f in snap.failures.items() if k[0] == name]
        last_error = max(failures, key=lambda f: f["at"]) if failures else None
        if loaded:
            status = "ready"
        elif any(k[0] == name for k in self._loading) or not self._initial_done:
            status = "loading"
        elif last_error:
            status = "failed"
        else:
            status = "not_served"
        return {"loaded": loaded, "status": status, "last_error": last_error}


def _model_names(listing: Iterable) -> list[str]:
    return [m if isinstance(m, str) else m.name for m in listing]


def _version_sort(v: str):
    return (0, int(v)) if str(v).isdigit() else (1, str(v))

