"""The live view's hub: what ``WS /v1/watch`` viewers see of the frames the service answers.

:meth:`ServedVersion.infer <service.served.ServedVersion.infer>` (every transport's one path) hands each answer of a
sensor to :meth:`WatchHub.publish`, but only while :attr:`WatchHub.viewers` is non-empty: with nobody watching a
frame costs one attribute test. Publishing never waits on a viewer. It keeps the sensor's latest answer (and a
reference to its preprocessed frame) and marks the sensor dirty for each interested viewer; a viewer whose previous
mark was not sent yet loses that answer (counted in ``tactile_watch_dropped``). Each viewer's own task
(service/routers/watch.py) sends what is dirty at most ``TACTILE_WATCH_MAX_HZ`` times a second, so a slow or stalled
viewer blocks only its own task and drops answers, never the rig.

Thumbnails are the model's input (the preprocessed frame, as the model saw it) downsampled to
``TACTILE_WATCH_THUMBNAIL_PX`` and PNG-encoded, made only for viewers that asked for them and at most
``TACTILE_WATCH_THUMBNAIL_HZ`` times a second per sensor, shared by every viewer.

Latency percentiles are the service's own measure of each answer (``InferenceResult.latency_ms``: decoding, the batch
queue, the model and the trust fields, from ``infer`` entered to answer ready), over the sensor's last
:data:`WINDOW` answers seen while someone watched; ``stream_dropped`` counts the stream frames the service dropped for
the sensor (its stream lanes outpaced, service/routers/stream.py) since it started.
"""

from __future__ import annotations

import asyncio
import base64
import time
from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from service.domain import Priority
from service.metrics import Metrics
from service.settings import Settings

# Answers per sensor the latency percentiles and the answer rate are taken over (at 60 Hz: the last ~4 s).
WINDOW = 256


@dataclass
class SensorLive:
    """One watched sensor: its latest answer, the frame behind it, and its recent latencies."""

    latest: dict
    frame: np.ndarray | None = None  # the latest preprocessed frame, (S, S) uint8 (a view into the batch)
    frame_seq: int = 0  # bumped with every new frame, so a cached thumbnail knows when it is stale
    answered: int = 0  # frames answered while watched
    latencies: deque = field(default_factory=lambda: deque(maxlen=WINDOW))
    times: deque = field(default_factory=lambda: deque(maxlen=WINDOW))  # monotonic time of each answer
    stats: dict | None = None  # the last _stats, shared by every viewer until a new answer comes
    stats_at: float = -1e9  # monotonic time it was computed
    stats_answered: int = -1  # answered when it was computed
    thumb: str | None = None  # data: URL of the last thumbnail made
    thumb_seq: int = -1  # frame_seq it was made from
    thumb_at: float = -1e9  # monotonic time it was made


@dataclass(eq=False)
class Viewer:
    """One ``/v1/watch`` socket: which sensor (None: all), whether it wants thumbnails, what it has not been sent."""

    sensor: str | None
    thumbnails: bool
    dirty: set[str] = field(default_factory=set)
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    thumb_sent: dict[str, int] = field(default_factory=dict)  # sensor -> frame_seq of the last thumbnail sent
    thumb_sent_at: dict[str, float] = field(default_factory=dict)
    sent: int = 0  # messages handed to the socket
    dropped: int = 0  # answers replaced by a newer one before they were sent


class WatchHub:
    def __init__(self, settings: Settings, metrics: Metrics | None = None, table=None):
        self.settings = settings
        self.metrics = metrics
        self.table = table  # the serving table: a sensor's canary runs are not its answers
        self.viewers: set[Viewer] = set()
        self.sensors: dict[str, SensorLive] = {}
        self.stream_dropped: dict[str, int] = {}
        self.thumbnails_made = 0
        self._thumb_period = 1.0 / settings.watch_thumbnail_hz if settings.watch_thumbnail_hz > 0 else None

    # ---- viewers ----------------------------------------------------------------------------------------

    def add(self, viewer: Viewer) -> None:
        self.viewers.add(viewer)
        # What others already watch is shown to a newcomer at once, not at the sensor's next answer.
        viewer.dirty.update(s for s in self.sensors if viewer.sensor in (None, s))
        if viewer.dirty:
            viewer.wake.set()
        self._gauge()

    def remove(self, viewer: Viewer) -> None:
        self.viewers.discard(viewer)
        if not self.viewers:
            # Nobody watches: let go of the frames and the windows (the next viewer starts afresh).
            self.sensors.clear()
        self._gauge()

    def _gauge(self) -> None:
        if self.metrics is not None:
            self.metrics.watch_viewers.set(len(self.viewers))

    # ---- the serving path's side: never blocks, never awaits ---------------------------------------------

    def publish(self, result, processed: np.ndarray, priority: Priority) -> None:
        """An answer of ``result.sensor`` (the last frame of a request stands for it); no-op without a sensor."""
        sensor = result.sensor
        if sensor is None or not self.viewers or self._is_canary(sensor, result):
            return
        now = time.monotonic()
        item = {
            "sensor": sensor,
            "model": result.model,
            "version": result.version,
            "transport": "stream" if priority is Priority.STREAM else "http",
            "values": result.predictions[-1],
            "units": result.units,
            "trust": result.trust[-1] if result.trust else None,
            "latency_ms": round(result.latency_ms, 3),
        }
        live = self.sensors.get(sensor)
        if live is None:
            live = self.sensors[sensor] = SensorLive(item)
        live.latest = item
        live.frame = processed[-1]
        live.frame_seq += 1
        n = len(processed)
        live.answered += n
        live.latencies.append(result.latency_ms)
        live.times.append(now)
        dropped = 0
        for v in self.viewers:
            if v.sensor is not None and v.sensor != sensor:
                continue
            if sensor in v.dirty:
                v.dropped += 1
                dropped += 1
            else:
                v.dirty.add(sensor)
            v.wake.set()
        if dropped and self.metrics is not None:
            self.metrics.watch_dropped.inc(dropped)

    def note_dropped(self, sensor: str) -> None:
        """A stream lane of ``sensor`` dropped a frame (the client outpaced the model)."""
        self.stream_dropped[sensor] = self.stream_dropped.get(sensor, 0) + 1

    def _is_canary(self, sensor: str, result) -> bool:
        table = self.table
        if table is None:
            return False
        state = table.snapshot.sensors.get(sensor)
        if state is None or state.canary is None or state.canary == state.serving:
            return False
        return (result.model, result.version) == tuple(state.canary)

    # ---- the viewer's side -----------------------------------------------------------------------------------

    def take(self, viewer: Viewer) -> dict | None:
        """The message for ``viewer`` now (its dirty sensors' latest answers), or None when nothing is new."""
        if not viewer.dirty:
            return None
        now = time.monotonic()
        items = []
        for sensor in sorted(viewer.dirty):
            live = self.sensors.get(sensor)
            if live is None:
                continue
            item = dict(live.latest)
            item.update(self._stats_for(sensor, live, now))
            if viewer.thumbnails and self._thumb_period is not None:
                thumb = self._thumbnail_for(viewer, sensor, live, now)
                if thumb is not None:
                    item["thumbnail"] = thumb
            items.append(item)
        viewer.dirty.clear()
        if not items:
            return None
        viewer.sent += 1
        if self.metrics is not None:
            self.metrics.watch_messages.inc()
        return {"type": "predictions", "t": round(time.time(), 3), "items": items, "viewer_dropped": viewer.dropped}

    def _stats_for(self, sensor: str, live: SensorLive, now: float) -> dict:
        """The sensor's window statistics: recomputed when it has new answers, at most once a watch period (the
        sort of 256 latencies is most of what a message costs; several viewers share one)."""
        if live.stats is None or (
            live.stats_answered != live.answered and now - live.stats_at >= 1.0 / self.settings.watch_max_hz
        ):
            live.stats = self._stats(sensor, live, now)
            live.stats_at, live.stats_answered = now, live.answered
        else:
            live.stats["stream_dropped"] = self.stream_dropped.get(sensor, 0)
        return live.stats

    def _stats(self, sensor: str, live: SensorLive, now: float) -> dict:
        lat = sorted(live.latencies)
        times = live.times
        span = times[-1] - times[0] if len(times) > 1 else 0.0
        rate = (len(times) - 1) / span if span > 0 and now - times[-1] < 2.0 else 0.0
        return {
            "p50_ms": round(_percentile(lat, 50), 3) if lat else None,
            "p99_ms": round(_percentile(lat, 99), 3) if lat else None,
            "answers_per_s": round(rate, 2),
            "answered": live.answered,
            "stream_dropped": self.stream_dropped.get(sensor, 0),
        }

    def _thumbnail_for(self, viewer: Viewer, sensor: str, live: SensorLive, now: float) -> str | None:
        """A thumbnail when this viewer's is due (rate) and the frame is new to it; made at most once a period."""
        if now - viewer.thumb_sent_at.get(sensor, -1e9) < self._thumb_period:
            return None
        if live.thumb is None or (live.thumb_seq != live.frame_seq and now - live.thumb_at >= self._thumb_period):
            live.thumb = self._encode(live.frame)
            live.thumb_seq, live.thumb_at = live.frame_seq, now
        if viewer.thumb_sent.get(sensor) == live.thumb_seq:
            return None  # it has this one already
        viewer.thumb_sent[sensor] = live.thumb_seq
        viewer.thumb_sent_at[sensor] = now
        return live.thumb

    def _encode(self, frame: np.ndarray) -> str:
        px = self.settings.watch_thumbnail_px
        if frame.shape[0] > px or frame.shape[1] > px:
            frame = cv2.resize(frame, (px, px), interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(frame))
        if not ok:  # cannot happen for a uint8 image; no thumbnail rather than a broken viewer
            return ""
        self.thumbnails_made += 1
        return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _percentile(ordered: list[float], q: float) -> float:
    """``np.percentile(ordered, q)`` (linear interpolation) of a sorted list, without numpy's per-call overhead."""
    pos = (len(ordered) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)
