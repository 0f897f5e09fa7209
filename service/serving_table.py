"""The serving table: which model versions are loaded, which sensor uses which, and hot reload from the store.

What is served is decided by the store alone: every model's ``serve_aliases`` (production and latest by default, and
the model's default reference: production if set, else latest) plus whatever each registered sensor's reference
points at. The serving table polls ``store.generation()``; when it changes it resolves everything again, loads and warms
the versions it does not have yet *beside* the ones serving, and swaps in a new immutable :class:`Snapshot` in one
assignment. A version that fails to load (hash mismatch, bad tensors, anything) is reported — structured log, the
``tactile_reload_failures`` counter and ``last_error`` in the models API — and whatever served before keeps serving.
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from service import promotion
from service.batcher import Batcher
from service.domain import NotServed, Priority
from service.logs import get_logger
from service.metrics import Metrics
from service.served import FrameDecoder, InferenceResult, SensorBinding, ServedVersion
from service.settings import Settings
from service.workers import background_executor, cancel_and_wait

log = get_logger("serving")

Key = tuple[str, str]  # (model name, version)
# A read of every reference is a few dozen small files; a writer would have to change the store this many times
# within consecutive reads to make the service accept a mixed one (and then only until the next poll).
_CONSISTENT_READ_TRIES = 5


def label(key: Key) -> str:
    return f"{key[0]}:{key[1]}"


@dataclass(frozen=True)
class Route:
    """Where frames of one request go: a served version, and the sensor whose preprocessing applies."""

    version: ServedVersion
    sensor: SensorBinding | None = None
    adapter: Key | None = None  # the calibration adapter (a store version on ``version``) that answers

    async def infer(self, frames: list[bytes], priority: Priority) -> InferenceResult:
        return await self.version.infer(frames, priority, self.sensor, self.adapter)


@dataclass(frozen=True)
class SensorState:
    id: str
    ref: str  # the reference the sensor was registered with, e.g. "default:production"
    record: Any  # model_store.SensorRecord
    wanted: Key | None  # what the reference resolves to in the store now
    serving: Key | None  # what actually serves it (the previous version while a new one failed to load)
    error: str | None = None
    canary: Key | None = None  # the candidate a share of its HTTP frames also runs on, when loaded

    @property
    def binding(self) -> SensorBinding:
        overrides = dict(self.record.preprocess_overrides or {}) or None
        return SensorBinding(self.id, overrides, self.record.reference_frame)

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
    models: dict[Key, ServedVersion] = field(default_factory=dict)
    refs: dict[str, Key] = field(default_factory=dict)  # served reference -> loaded version
    wanted_refs: dict[str, Key] = field(default_factory=dict)  # reference -> what the store says now
    sensors: dict[str, SensorState] = field(default_factory=dict)
    failures: dict[Key, dict] = field(default_factory=dict)  # versions wanted but failing to load
    # Model names whose default reference points at nothing (an alias at a removed version): name -> why.
    unresolved: dict[str, str] = field(default_factory=dict)
    # Adapter versions served in a backbone's bank (not as models of their own): adapter -> backbone.
    adapters: dict[Key, Key] = field(default_factory=dict)

    def route(self, key: Key, sensor: SensorBinding | None = None) -> Route:
        """The route of a served key: a loaded version, or an adapter in its backbone's bank."""
        if key in self.adapters:
            return Route(self.models[self.adapters[key]], sensor, key)
        return Route(self.models[key], sensor)


class ServingTable:
    def __init__(self, store, settings: Settings, metrics: Metrics, decoder: FrameDecoder | None = None, watch=None):
        self.store = store
        self.watch = watch  # service.watch.WatchHub every loaded version mirrors its answers to (the live view)
        self.settings = settings
        self.metrics = metrics
        self._own_decoder = decoder is None
        self.decoder = decoder or FrameDecoder(
            settings.preprocess_threads,
            max_side=settings.max_frame_side,
            max_bytes=settings.max_frame_bytes,
            max_pixels=settings.max_frame_pixels,
        )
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
        self._store_models: set[str] = set()
        self._refusals_reported: set[tuple[Key, Key]] = set()  # counted and logged once each

    # ---- life cycle -------------------------------------------------------------------------------------------

    def start(self, seed=None) -> None:
        """Begin loading in the background (``seed``: a blocking callable run first, e.g. seeding an empty store)."""
        self.started_at = time.perf_counter()
        self._task = asyncio.get_running_loop().create_task(self._main(seed), name="serving-table")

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
            "serving table ready",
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
            await m.close()
        self._snapshot = Snapshot()
        self._loader.shutdown(wait=False, cancel_futures=True)
        if self._own_decoder:
            self.decoder.close()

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

    async def route_for_sensor(self, sensor_id: str, *, ask_store: bool = True) -> Route:
        """The served version and binding of a sensor, or :class:`NotServed` saying why not.

        ``ask_store=False`` answers from the loaded table alone (a hand socket's unknown ids must cost nothing);
        with it, a sensor not in the table is looked up in the store, to tell "just registered" from "unknown".
        """
        snap = self._snapshot
        state = snap.sensors.get(sensor_id)
        if state is None or state.serving is None:
            await self._explain_missing_sensor(sensor_id, state, ask_store)
        return snap.route(state.serving, state.binding)

    async def _explain_missing_sensor(self, sensor_id: str, state: SensorState | None, ask_store: bool):
        if state is None:
            unknown = NotServed("unknown", f"unknown sensor {sensor_id!r}; see GET /v1/sensors")
            if not ask_store:
                raise unknown
            # Registered a moment ago (the next reload will load it) or unknown: ask the store.
            from model_store.errors import InvalidReferenceError, NotFoundError

            try:
                record = await asyncio.to_thread(self.store.get_sensor, sensor_id)
            except InvalidReferenceError as e:
                raise NotServed("invalid", str(e)) from None
            except NotFoundError:
                raise unknown from None
            if record is None:
                raise unknown
            raise NotServed("loading", f"sensor {sensor_id!r} was just registered; its model is loading")
        if state.wanted is None:
            raise NotServed(
                "unresolvable",
                f"sensor {sensor_id!r} uses model {state.ref!r}, which is not in the store: {state.error}",
            )
        if state.error:
            raise NotServed("failed", f"sensor {sensor_id!r}: its model failed to load: {state.error}")
        raise NotServed("loading", f"sensor {sensor_id!r}: model {label(state.wanted)} is loading")

    def canary_for(self, sensor_id: str) -> tuple[Route, float] | None:
        """The candidate route and share of a sensor's canary, when it has one that is loaded."""
        snap = self._snapshot
        state = snap.sensors.get(sensor_id)
        if state is None or state.canary is None or not state.record.canary_share:
            return None
        if state.canary not in snap.models and state.canary not in snap.adapters:
            return None
        return snap.route(state.canary, state.binding), float(state.record.canary_share)

    async def route_for_model(self, name: str, version: str | None = None) -> Route:
        """A model by name (its default reference) or by explicit version, with its checkpoint's own preprocessing."""
        snap = self._snapshot
        if version is None:
            key = snap.refs.get(name)
            if key is not None:
                return snap.route(key)
            if name in snap.unresolved:
                raise NotServed("unresolvable", f"model {name}: {snap.unresolved[name]}")
            if name in snap.wanted_refs:
                wanted = snap.wanted_refs[name]
                if wanted in snap.failures:
                    raise NotServed("failed", f"model {name} failed to load: {snap.failures[wanted]['message']}")
                raise NotServed("loading", f"model {name} is loading")
        else:
            key = (name, version)
            if key in snap.models or key in snap.adapters:
                return snap.route(key)
            if key in snap.failures:
                raise NotServed("failed", f"model {label(key)} failed to load: {snap.failures[key]['message']}")
        await self._explain_missing_model(name, version)

    async def _explain_missing_model(self, name: str, version: str | None):
        from model_store.errors import InvalidReferenceError, NotFoundError

        try:
            versions = await asyncio.to_thread(self.store.versions, name)
        except InvalidReferenceError as e:
            raise NotServed("invalid", str(e)) from None
        except NotFoundError:
            versions = []
        if not versions:
            if name in self.store_model_names():
                raise NotServed("unresolvable", f"model {name!r} has no versions left in the store")
            raise NotServed("unknown", f"unknown model {name!r}; see GET /v1/models")
        if version is not None and version not in [v.version for v in versions]:
            raise NotServed("unknown", f"model {name!r} has no version {version!r}")
        if not self._initial_done or (name, version) in self._loading:
            raise NotServed("loading", f"model {name} is loading")
        if version is not None:
            raise NotServed(
                "not_served",
                f"model {name} version {version} is in the store but not served; point an alias or a sensor at it",
            )
        raise NotServed("loading", f"model {name} is loading")

    def store_model_names(self) -> set[str]:
        """Model names the last reload saw in the store (whether or not any version resolves)."""
        return set(self._store_models)

    # ---- reload ---------------------------------------------------------------------------------------------

    def _desired(self) -> tuple[str, dict[str, Key], dict[str, str], list[tuple[Any, Key | None, str | None]]]:
        """Resolve every reference the service should serve in one state of the store (blocking).

        The references are read one file at a time, so a writer moving an alias in between would give a mix of
        two states (one reference on the old version, one on the new). The read is repeated until the store's
        generation is the same before and after it; the generation returned is the state that was read.
        """
        for _ in range(_CONSISTENT_READ_TRIES):
            before = self.store.generation()
            refs, unresolved, sensors = self._resolve_all()
            if self.store.generation() == before:
                break
        # After the tries (a writer changing the store non-stop) the last, possibly mixed, read is used: it is
        # labelled with the generation read before it, which has since changed, so the next poll reads again.
        return before, refs, unresolved, sensors

    def _resolve_all(self) -> tuple[dict[str, Key], dict[str, str], list[tuple[Any, Key | None, str | None]]]:
        store = self.store
        refs: dict[str, Key] = {}
        unresolved: dict[str, str] = {}
        names = _model_names(store.list_models())
        self._store_models = set(names)
        for name in names:
            try:
                aliases = store.aliases(name)
            except Exception as e:
                unresolved[name] = str(e)
                log.warning("cannot read the aliases of a model", extra={"model": name, "error": str(e)})
                continue
            try:
                info = store.resolve(name)
                refs[name] = (info.name, str(info.version))
            except Exception as e:
                # e.g. production points at a removed version: reported (409 unresolvable, readiness), not served
                # from another version, and not "loading" forever.
                unresolved[name] = str(e)
                log.warning("cannot resolve model", extra={"model": name, "error": str(e)})
            for alias in self.settings.serve_aliases:
                if alias in aliases:
                    try:
                        info = store.resolve(f"{name}:{alias}")
                    except Exception as e:
                        log.warning("cannot resolve alias", extra={"model": name, "alias": alias, "error": str(e)})
                        continue
                    refs[f"{name}:{alias}"] = (name, str(info.version))
        sensors = []
        resolved: dict[str, tuple[Key | None, str | None]] = {}  # many sensors share a reference: resolve it once
        for rec in store.list_sensors():
            hit = resolved.get(rec.model)
            if hit is None:
                try:
                    hit = (store.resolve_key(rec.model), None)  # no manifest read: loading checks the version
                except Exception as e:
                    hit = (None, str(e))
                resolved[rec.model] = hit
            sensors.append((rec, *hit))
            if rec.canary:  # a candidate is resolved and loaded like any reference (it serves no traffic)
                try:
                    refs[f"canary:{rec.id}"] = store.resolve_key(rec.canary)
                except Exception as e:
                    log.warning("cannot resolve a canary", extra={"sensor": rec.id, "error": str(e)})
        return refs, unresolved, sensors

    def _still_in_store(self, key: Key) -> bool:
        try:
            self.store.resolve(f"{key[0]}:{key[1]}")
            return True
        except Exception:
            return False

    async def reload(self, force: bool = False) -> bool:
        """Bring the loaded set in line with the store; True when a new snapshot was swapped in."""
        async with self._reload_lock:
            generation = await asyncio.to_thread(self.store.generation)
            old = self._snapshot
            if not force and generation == old.generation:
                return False
            generation, wanted_refs, unresolved, sensor_rows = await asyncio.to_thread(self._desired)
            # A newer version worse on the same held-back frames does not take a served reference's traffic
            # (service/promotion.py): those references keep their version, and the refusal is reported below.
            refused = await self._promotion_refusals(old, wanted_refs, sensor_rows)
            held: dict[str, tuple[Key, str]] = {}  # sensor id -> (what the store wants, why it was refused)
            if refused:
                wanted_refs = {
                    ref: old.refs[ref] if (old.refs.get(ref), key) in refused else key
                    for ref, key in wanted_refs.items()
                }
                rows = []
                for rec, key, err in sensor_rows:
                    prev = old.sensors.get(rec.id)
                    why = refused.get((prev.serving, key)) if prev is not None and prev.ref == rec.model else None
                    if why is not None:
                        held[rec.id] = (key, f"version {key[1]} of {key[0]} was refused for promotion: {why}")
                        key, err = prev.serving, None
                    rows.append((rec, key, err))
                sensor_rows = rows
            needed: list[Key] = list(dict.fromkeys([*wanted_refs.values(), *(k for _, k, _ in sensor_rows if k)]))

            # Adapter versions are served in their backbone's bank: the backbone is what gets loaded.
            parents = await asyncio.to_thread(self._adapter_parents, needed)
            backbones = list(dict.fromkeys([k for k in needed if k not in parents] + list(parents.values())))
            models: dict[Key, ServedVersion] = {}
            failures: dict[Key, dict] = {}
            for key in backbones:
                if key in old.models:
                    models[key] = old.models[key]
                    continue
                try:
                    models[key] = await self._load(key)
                except Exception as e:
                    failures[key] = self._report_failure(key, e)
            adapters: dict[Key, Key] = {}
            for key, parent in parents.items():
                if parent not in models:
                    why = failures.get(parent, {}).get("message", "not loaded")
                    failures[key] = {
                        "version": key[1],
                        "message": f"its parent {label(parent)}: {why}",
                        "at": time.time(),
                    }
                    continue
                try:
                    # Resident before it takes traffic: a load that fails leaves the sensor on what it had.
                    await models[parent].ensure_adapter(key)
                    adapters[key] = parent
                except Exception as e:
                    failures[key] = self._report_failure(key, e)

            # Only a version that *failed to load* is covered for by the one served before it, and only while that
            # one is still in the store: a reference that no longer resolves (a version removed with --force, an
            # alias at nothing) stops being served at once, instead of answering from a deleted version forever.
            kept: dict[Key, bool] = {}

            def keep(key: Key) -> bool:
                if key not in kept:
                    kept[key] = key in old.models and self._still_in_store(key)
                return kept[key]

            fallbacks = {old.refs[ref] for ref, key in wanted_refs.items() if key in failures and ref in old.refs}
            fallbacks |= {
                old.sensors[rec.id].serving
                for rec, key, _ in sensor_rows
                if key in failures
                and rec.id in old.sensors
                and old.sensors[rec.id].serving is not None
                and old.sensors[rec.id].ref == rec.model
            }
            fallbacks -= models.keys()
            if fallbacks:
                alive = await asyncio.to_thread(lambda: {k for k in fallbacks if keep(k)})
            else:
                alive = set()
            for key in alive:
                models[key] = old.models[key]
            for key in fallbacks:  # an adapter that served before, on a backbone still served
                parent = old.adapters.get(key)
                if parent is not None and parent in models and await asyncio.to_thread(self._still_in_store, key):
                    adapters[key] = parent
            servable = models.keys() | adapters.keys()

            refs: dict[str, Key] = {}
            for ref, key in wanted_refs.items():
                if key in servable:
                    refs[ref] = key
                elif key in failures and ref in old.refs and old.refs[ref] in servable:
                    refs[ref] = old.refs[ref]
            sensors: dict[str, SensorState] = {}
            for rec, key, err in sensor_rows:
                prev = old.sensors.get(rec.id)
                serving = None
                error = err
                if key is not None and key in servable:
                    serving = key
                elif key is not None and key in failures:
                    error = f"version {key[1]} of {key[0]} failed to load: {failures[key]['message']}"
                    # The previous version keeps serving this sensor while its new one cannot load.
                    if prev is not None and prev.serving in servable and prev.ref == rec.model:
                        serving = prev.serving
                sensors[rec.id] = SensorState(rec.id, rec.model, rec, key, serving, error)

            for sid, st in sensors.items():
                cand = refs.get(f"canary:{sid}")
                if cand is not None and st.record.canary:
                    sensors[sid] = SensorState(st.id, st.ref, st.record, st.wanted, st.serving, st.error, cand)
            for sid, (store_key, why) in held.items():
                st = sensors[sid]
                sensors[sid] = SensorState(st.id, st.ref, st.record, store_key, st.serving, why, st.canary)
            for (_, cand), why in refused.items():
                if cand not in servable:  # reported like a failed load: last_error, readiness, the sensors' error
                    failures[cand] = {"version": cand[1], "message": f"refused for promotion: {why}", "at": time.time()}
            new = Snapshot(generation, models, refs, wanted_refs, sensors, failures, unresolved, adapters)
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
            for key in old.adapters.keys() - adapters.keys():
                parent = old.adapters[key]
                if parent in models:  # its backbone stays: only the adapter goes (after the grace period)
                    self._retire_adapter(models[parent], label(key))
            changed = old.models.keys() != models.keys() or old.refs != refs or old.unresolved != unresolved
            if changed or failures:
                log.info(
                    "serving table reloaded",
                    extra={
                        "generation": str(generation),
                        "models": sorted(label(k) for k in models),
                        "refs": {r: label(k) for r, k in sorted(refs.items())},
                        "failed": sorted(label(k) for k in failures),
                        "unresolved": unresolved,
                    },
                )
            return True

    async def _promotion_refusals(self, old: Snapshot, wanted_refs, sensor_rows) -> dict[tuple[Key, Key], str]:
        """``{(serving version, newer candidate): why}`` for the moves to a newer version the guard refuses."""
        tolerance = self.settings.promotion_tolerance
        if tolerance is None:
            return {}
        moves: set[tuple[Key, Key]] = set()
        for ref, key in wanted_refs.items():
            cur = old.refs.get(ref)
            if cur is not None and key != cur and not ref.startswith("canary:"):  # a canary serves no traffic
                moves.add((cur, key))
        for rec, key, _ in sensor_rows:
            prev = old.sensors.get(rec.id)
            if key is not None and prev is not None and prev.serving is not None and prev.ref == rec.model:
                if key != prev.serving:
                    moves.add((prev.serving, key))
        moves = {
            (cur, cand)
            for cur, cand in moves
            if cur in old.models and cur[0] == cand[0] and promotion.is_newer(cand[1], cur[1])
        }
        if not moves:
            return {}

        def judge() -> dict[tuple[Key, Key], str]:
            out = {}
            for cur, cand in moves:
                try:
                    manifest = self.store.manifest(*cand)
                except Exception:
                    continue  # unreadable: loading it reports why
                why = promotion.refusal(old.models[cur].manifest, manifest, tolerance)
                if why is not None and self._still_in_store(cur):
                    out[(cur, cand)] = why
            return out

        refused = await asyncio.to_thread(judge)
        for (cur, cand), why in refused.items():
            if (cur, cand) not in self._refusals_reported:
                self._refusals_reported.add((cur, cand))
                self.metrics.promotions_refused.labels(cand[0]).inc()
                log.warning(
                    "promotion refused; the serving version keeps its traffic",
                    extra={"model": cand[0], "candidate": cand[1], "serving": cur[1], "why": why},
                )
        return refused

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
        predictor = Predictor(
            model,
            meta,
            precision=self.settings.precision,
            channels_last=self.settings.channels_last,
            compile=self.settings.compile,
        )
        predictor.warmup()
        return predictor, manifest, time.perf_counter() - t0

    async def _load(self, key: Key) -> ServedVersion:
        self._loading.add(key)
        try:
            predictor, manifest, seconds = await asyncio.get_running_loop().run_in_executor(
                self._loader, self._load_blocking, key
            )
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
        version = ServedVersion(
            key[0], key[1], predictor, batcher, self.decoder, manifest, time.time(), seconds, self.metrics
        )
        sha = (manifest.get("files") or {}).get("model.safetensors")
        version.adapter_loader = functools.partial(self._read_adapter, parent_sha256=sha)
        version.loader = self._loader
        version.adapter_budget_bytes = int(self.settings.adapter_memory_mib * 1024 * 1024)
        version.watch = self.watch
        return version

    def _read_adapter(self, key: Key, parent_sha256: str):
        from tactile.calibration import read_adapter

        return read_adapter(self.store, key[0], key[1], parent_sha256)

    def _retire_adapter(self, version: ServedVersion, adapter: str) -> None:
        async def later():
            await asyncio.sleep(self.settings.unload_grace_s)
            if adapter not in {label(k) for k in self._snapshot.adapters}:  # not bound again meanwhile
                await version.drop_adapter(adapter)
                log.info("adapter unloaded", extra={"model": version.label, "adapter": adapter})

        t = asyncio.get_running_loop().create_task(later())
        self._retiring.add(t)
        t.add_done_callback(self._retiring.discard)

    def _adapter_parents(self, keys: list[Key]) -> dict[Key, Key]:
        """Which of ``keys`` are adapter versions, and the backbone each applies to (blocking: manifests)."""
        from tactile.calibration import adapter_parent

        out = {}
        for key in keys:
            try:
                parent = adapter_parent(self.store.manifest(*key))
            except Exception:
                continue  # unreadable: loading it reports why
            if parent is not None:
                out[key] = parent
        return out

    def _retire(self, model: ServedVersion) -> None:
        """Unload a replaced version after a grace period, so requests already routed to it finish."""

        async def later():
            await asyncio.sleep(self.settings.unload_grace_s)
            await model.close()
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
        predictor, _, _ = await asyncio.get_running_loop().run_in_executor(
            self._loader, self._load_blocking, (name, version)
        )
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
                {
                    "version": key[1],
                    "refs": refs,
                    "sensors": users,
                    "loaded_at": m.loaded_at,
                    "load_seconds": round(m.load_seconds, 3),
                    "adapters": sorted(label(a) for a, p in snap.adapters.items() if p == key),
                }
            )
        for key, parent in sorted(snap.adapters.items(), key=lambda kv: _version_sort(kv[0][1])):
            if key[0] != name:
                continue
            info = snap.models[parent].adapters().get(label(key))  # None: evicted, reloaded on its next frame
            loaded.append(
                {
                    "version": key[1],
                    "refs": sorted(r for r, k in snap.refs.items() if k == key),
                    "sensors": sorted(s.id for s in snap.sensors.values() if s.serving == key),
                    "loaded_at": info.loaded_at if info else None,
                    "load_seconds": round(info.load_seconds, 3) if info else None,
                    "adapter_of": label(parent),
                    "resident": info is not None,
                }
            )
        failures = [f for k, f in snap.failures.items() if k[0] == name]
        last_error = max(failures, key=lambda f: f["at"]) if failures else None
        if name in snap.unresolved:
            # Its default reference points at nothing: that is the state to report, whatever else is loaded.
            return {
                "loaded": loaded,
                "status": "unresolvable",
                "last_error": {"version": None, "message": snap.unresolved[name], "at": time.time()},
            }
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
