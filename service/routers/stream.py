"""WebSocket streaming: ``WS /v1/stream?sensor=ID`` (one fingertip) and ``WS /v1/stream`` (a whole hand).

Protocol (also in docs/service.md):

* One fingertip: every binary message is one frame (PNG/JPEG bytes).
* A hand: every binary message is ``[1 byte: n][n bytes: sensor id, UTF-8][frame bytes]``.
* Each frame gets a sequence number ``seq`` (per sensor, per socket, from 0) when it arrives, and one JSON answer
  ``{"seq", "sensor", "model", "version", <targets...>, "trust", "latency_ms", "dropped"}`` (``trust``: see
  tactile.trust) or, when that frame cannot be used,
  ``{"seq", "sensor", "error", "code"}``. Answers of one sensor come in ``seq`` order. The socket's first message,
  whatever it is, also carries ``"replica"``: the id of the replica serving the socket (the handshake's
  ``x-tactile-replica`` header says the same).
* Each sensor of a socket holds at most ``TACTILE_WS_PENDING_FRAMES`` unprocessed frames; when a new frame arrives and
  the buffer is full the *oldest* is dropped (a controller wants the newest contact state) and ``dropped`` counts the
  sensor's dropped frames so far. Answered + dropped = sent, always; memory stays bounded.
* A message larger than ``TACTILE_WS_MAX_MESSAGE_BYTES`` gets an error message and the socket is closed with 1009.
  Text messages, malformed hand framing and unknown sensors get an error message; the socket stays open.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections import deque
from dataclasses import dataclass, field

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState
from tactile_client.framing import FramingError, unpack

from service.deps import MetricsDep, SettingsDep, TableDep
from service.domain import NotServed, Priority, Reloaded
from service.errors import stream_answer
from service.logs import get_logger
from service.middleware import replica_header
from service.served import json_safe

router = APIRouter(tags=["stream"])
log = get_logger("stream")

CLOSE_POLICY = 1008
CLOSE_TOO_BIG = 1009
ENDPOINT = "/v1/stream"


@dataclass
class Lane:
    """One sensor's frames on one socket: a bounded drop-oldest buffer and the task that drains it in order."""

    sensor: str
    capacity: int
    pending: deque = field(default_factory=deque)
    seq: int = 0
    dropped: int = 0
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    task: asyncio.Task | None = None
    tokens: float = 0.0  # the frame-rate budget (a token bucket, full when the lane opens), see StreamSocket._pace
    refilled: float = 0.0  # monotonic time the bucket was last topped up


class StreamSocket:
    def __init__(self, ws: WebSocket, table, settings, metrics, sensor: str | None):
        self.ws = ws
        self.table = table
        self.settings = settings
        self.metrics = metrics
        self.single = sensor
        self.lanes: dict[str, Lane] = {}
        self.outbox: asyncio.Queue[str | None] = asyncio.Queue(maxsize=settings.ws_send_buffer)
        self.closed = False
        # The first message of a socket (an answer or an error) names the replica serving it, as HTTP responses
        # do in x-tactile-replica: behind Ray Serve's proxy a socket stays on one replica for its whole life.
        self.replica = getattr(ws.app.state, "replica", None)
        # Pending frames hold their bytes against the process's in-flight budget (TACTILE_MAX_INFLIGHT_BODY_BYTES),
        # shared with HTTP bodies: many hand sockets with big frames cannot grow the process without bound.
        self.budget = getattr(ws.app.state, "body_budget", None)
        self.watch = getattr(ws.app.state, "watch", None)

    # ---- sending: one task, so answers are never interleaved and a slow reader only blocks its own socket ----

    async def _sender(self) -> None:
        try:
            while True:
                text = await self.outbox.get()
                if text is None:
                    return
                await self.ws.send_text(text)
        except (WebSocketDisconnect, RuntimeError, OSError):
            self.closed = True
            # The client is gone: keep emptying the outbox so no lane (or the receive loop) waits on it forever.
            while await self.outbox.get() is not None:
                pass

    async def emit(self, message: dict) -> None:
        if not self.closed:
            if self.replica is not None:
                message = {**message, "replica": self.replica}
                self.replica = None
            # Valid JSON always: a non-finite value is null, as in the HTTP answers (json.dumps would write NaN).
            await self.outbox.put(json.dumps(json_safe(message), allow_nan=False))

    # ---- receiving ------------------------------------------------------------------------------------------

    async def run(self) -> None:
        sender = asyncio.get_running_loop().create_task(self._sender())
        try:
            if self.single is not None and not await self._open_lane(self.single):
                await self._drain_and_close(sender, CLOSE_POLICY)
                return
            while not self.closed:
                message = await self.ws.receive()
                if message["type"] == "websocket.disconnect":
                    break
                data = message.get("bytes")
                if data is None:
                    await self.emit(
                        {
                            "error": "send frames as binary WebSocket messages (see docs/service.md)",
                            "code": "text_message",
                        }
                    )
                    continue
                if len(data) > self.settings.ws_max_message_bytes:
                    await self.emit(
                        {
                            "error": f"message is {len(data)} bytes; the limit is {self.settings.ws_max_message_bytes}",
                            "code": "message_too_big",
                        }
                    )
                    await self._drain_and_close(sender, CLOSE_TOO_BIG)
                    return
                if self.single is not None:
                    await self._pace(self.lanes[self.single])
                    await self._push(self.lanes[self.single], data)
                    continue
                parsed = self._split_hand_message(data)
                if isinstance(parsed, dict):
                    await self.emit(parsed)
                    continue
                sensor, frame = parsed
                lane = self.lanes.get(sensor)
                if lane is None:
                    if len(self.lanes) >= self.settings.ws_max_sensors_per_socket:
                        await self.emit(
                            {
                                "sensor": sensor,
                                "error": f"this socket already streams {len(self.lanes)} sensors, the limit",
                                "code": "too_many_sensors",
                            }
                        )
                        continue
                    if not await self._open_lane(sensor):
                        continue
                    lane = self.lanes[sensor]
                await self._pace(lane)
                await self._push(lane, frame)
        except WebSocketDisconnect:
            pass
        except RuntimeError as e:  # receive() after the connection went away
            log.debug("stream ended", extra={"reason": str(e)})
        finally:
            self.closed = True
            for lane in self.lanes.values():
                if lane.task is not None:
                    lane.task.cancel()
            sender.cancel()
            await asyncio.gather(
                sender, *(lane.task for lane in self.lanes.values() if lane.task), return_exceptions=True
            )
            for lane in self.lanes.values():
                for _, frame, _ in lane.pending:
                    self._release(frame)
                lane.pending.clear()

    async def _drain_and_close(self, sender: asyncio.Task, code: int) -> None:
        await self.outbox.put(None)
        try:
            async with asyncio.timeout(2.0):
                await sender
        except TimeoutError:
            sender.cancel()
        self.closed = True
        if self.ws.application_state == WebSocketState.CONNECTED:
            try:
                await self.ws.close(code)
            except (RuntimeError, OSError):
                pass

    def _split_hand_message(self, data: bytes):
        """``[n][id][frame]`` -> (sensor id, frame) or an error message (the framing is the client's own module)."""
        try:
            return unpack(data)
        except FramingError as e:
            return {"error": str(e), "code": "bad_framing"}

    async def _open_lane(self, sensor: str) -> bool:
        # A hand socket asks the loaded table only: an unknown id costs a dict lookup, never a store read (a sensor
        # registered outside the API is known after the next reload, within TACTILE_RELOAD_POLL_S).
        try:
            await self.table.route_for_sensor(sensor, ask_store=self.single is not None)
        except NotServed as e:
            if not e.retryable:
                await self.emit({"sensor": sensor, "error": e.message, "code": e.code})
                return False
            # Its model is loading: open the lane; its frames get an error answer until the model is ready.
        lane = Lane(
            sensor=sensor, capacity=self.settings.ws_pending_frames, tokens=self._burst(), refilled=time.monotonic()
        )
        lane.task = asyncio.get_running_loop().create_task(self._drain_lane(lane), name=f"lane-{sensor}")
        self.lanes[sensor] = lane
        return True

    def _burst(self) -> float:
        """Frames a sensor may send at once before its rate limit applies: a quarter second's worth."""
        return max(1.0, self.settings.ws_max_fps_per_sensor / 4)

    async def _pace(self, lane: Lane) -> None:
        """Hold the receive loop while ``lane`` is over ``ws_max_fps_per_sensor``: the frames wait in the
        client's socket (back-pressure), so a flood is slowed at its source instead of read and dropped here."""
        rate = self.settings.ws_max_fps_per_sensor
        if rate <= 0:
            return
        now = time.monotonic()
        lane.tokens = min(self._burst(), lane.tokens + (now - lane.refilled) * rate)
        lane.refilled = now
        if lane.tokens < 1.0:
            wait = (1.0 - lane.tokens) / rate
            self.metrics.ws_paced.labels(lane.sensor).inc()
            await asyncio.sleep(wait)
            lane.tokens, lane.refilled = 1.0, time.monotonic()
        lane.tokens -= 1.0

    def _release(self, frame: bytes) -> None:
        if self.budget is not None:
            self.budget.release(len(frame))

    async def _push(self, lane: Lane, frame: bytes) -> None:
        if self.budget is not None and not self.budget.try_acquire(len(frame)):
            seq, lane.seq = lane.seq, lane.seq + 1
            self.metrics.answered(ENDPOINT, "WS", 503)
            await self.emit(
                {
                    "seq": seq,
                    "sensor": lane.sensor,
                    "code": "overloaded",
                    "error": "the service holds its limit of frame bytes in flight; this frame was not taken",
                }
            )
            return
        if len(lane.pending) >= lane.capacity:
            _, old, _ = lane.pending.popleft()  # drop the oldest unprocessed frame, keep the newest
            self._release(old)
            lane.dropped += 1
            self.metrics.dropped.labels(lane.sensor).inc()
            if self.watch is not None:
                self.watch.note_dropped(lane.sensor)  # the live view shows each sensor's dropped frames
        lane.pending.append((lane.seq, frame, time.perf_counter()))
        lane.seq += 1
        lane.wake.set()

    # ---- processing: one frame of a lane at a time, so its answers stay in order ----------------------------

    async def _drain_lane(self, lane: Lane) -> None:
        while not self.closed:
            if not lane.pending:
                lane.wake.clear()
                await lane.wake.wait()
                continue
            seq, frame, t0 = lane.pending.popleft()
            try:
                answer = await self._answer(lane, seq, frame, t0)
            finally:
                self._release(frame)
            await self.emit(answer)

    async def _answer(self, lane: Lane, seq: int, frame: bytes, t0: float) -> dict:
        try:
            try:
                route = await self.table.route_for_sensor(lane.sensor, ask_store=self.single is not None)
                result = await route.infer([frame], Priority.STREAM)
            except Reloaded:
                # The version was swapped out under this frame: route it again, to the new one (once).
                route = await self.table.route_for_sensor(lane.sensor, ask_store=self.single is not None)
                result = await route.infer([frame], Priority.STREAM)
        except asyncio.CancelledError:
            raise
        except Exception as e:
            answer = stream_answer(e, self.settings.retry_after_s)
            if answer is None:  # a bug, not the client's fault: report it on this frame and keep streaming
                log.exception("stream frame failed", extra={"sensor": lane.sensor, "seq": seq})
                self.metrics.answered(ENDPOINT, "WS", 500)
                return {
                    "seq": seq,
                    "sensor": lane.sensor,
                    "error": f"internal error: {type(e).__name__}",
                    "code": "internal_error",
                }
            self.metrics.answered(ENDPOINT, "WS", answer.status)
            return {"seq": seq, "sensor": lane.sensor, "error": answer.message, "code": answer.code}
        latency = time.perf_counter() - t0
        self.metrics.answered(ENDPOINT, "WS", 200, latency)
        return {
            "seq": seq,
            "sensor": lane.sensor,
            "model": result.model,
            "version": result.version,
            **result.predictions[0],
            "trust": result.trust[0],
            "latency_ms": round(latency * 1000.0, 3),
            "dropped": lane.dropped,
        }


@router.websocket("/v1/stream")
async def stream(
    websocket: WebSocket,
    table: TableDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    sensor: str | None = None,
):
    replica = getattr(websocket.app.state, "replica", None)
    await websocket.accept(headers=[replica_header(replica)] if replica else None)
    metrics.ws_connections.inc()
    try:
        await StreamSocket(websocket, table, settings, metrics, sensor).run()
    finally:
        metrics.ws_connections.dec()
