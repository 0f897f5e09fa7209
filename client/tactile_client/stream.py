"""WebSocket streams: ``WS /v1/stream?sensor=ID`` (one fingertip) and ``WS /v1/stream`` (a hand, one socket).

Protocol (service/routers/stream.py): every frame gets a ``seq`` (per sensor, per socket, from 0) and one JSON answer
in ``seq`` order; when the service's buffer for a sensor is full it drops the oldest frame and ``dropped`` counts the
sensor's drops on that socket so far. So per socket ``answered + dropped == sent``.

This client keeps, per sensor and over every socket of the stream, ``sent``, ``answered``, ``dropped`` and ``lost``.
If the socket drops, it reconnects (bounded retries, exponential backoff); the frames in flight at the drop (sent,
neither answered nor reported dropped), and a frame whose send failed, count as ``lost``; ``disconnects`` records
each drop. ``StreamAnswer.seq`` keeps counting across reconnects, and ``StreamAnswer.rtt_ms`` is the end-to-end
latency on the client: from just before the frame was sent to the arrival of its answer.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from urllib.parse import quote

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from tactile_client.errors import NotFound, StreamClosed, TactileError
from tactile_client.frames import to_bytes
from tactile_client.framing import pack
from tactile_client.results import StreamAnswer

PERMANENT_CLOSE = {1008: "policy", 1009: "message_too_big"}  # the service closed for a reason a retry does not fix
_CONNECT_ERRORS = (OSError, InvalidHandshake, TimeoutError, asyncio.TimeoutError)
_TIMEOUT = getattr(asyncio, "timeout", None)  # Python >= 3.11; recv() may be cancelled safely (websockets' docs)


@dataclass
class Counts:
    """One sensor's frames over the whole stream: ``answered + dropped + lost + in_flight == sent``."""

    sent: int = 0
    answered: int = 0
    dropped: int = 0
    lost: int = 0

    @property
    def in_flight(self) -> int:
        return self.sent - self.answered - self.dropped - self.lost


@dataclass
class _Lane:
    counts: Counts
    base: int = 0  # the stream seq of this socket's seq 0
    sock_sent: int = 0
    sock_answered: int = 0
    sock_dropped: int = 0
    # (stream seq, perf_counter() just before it was sent) of the frames in flight, oldest first (answers and drops
    # come in seq order, so both end at the front)
    sent_at: deque = field(default_factory=deque)

    @property
    def outstanding(self) -> int:
        return self.sock_sent - self.sock_answered - self.sock_dropped


@dataclass(frozen=True)
class Disconnect:
    """A socket of the stream that went away: when (``time.monotonic()``), why, and the frames it took with it."""

    at: float
    reason: str
    lost: int


class _Accounting:
    def __init__(self, sensors: list[str], single: bool):
        if not sensors:
            raise ValueError("a stream needs at least one sensor")
        self.single = sensors[0] if single else None
        self.lanes: dict[str, _Lane] = {s: _Lane(Counts()) for s in sensors}
        self.lock = threading.Lock()
        self.reconnects = 0
        self.generation = 0  # which socket of the stream is the current one
        self.disconnects: list[Disconnect] = []
        self.last_error: dict | None = None
        self.info: dict = {}  # fields of the service's messages that answer no frame

    def lane(self, sensor: str) -> _Lane:
        if sensor not in self.lanes:
            self.lanes[sensor] = _Lane(Counts())
        return self.lanes[sensor]

    def sent(self, sensor: str, t: float, generation: int) -> int:
        """Count a frame about to go out on socket ``generation``; its stream seq. Counted before the send, so its
        answer can never arrive first; a frame meant for a socket already gone is lost."""
        with self.lock:
            lane = self.lane(sensor)
            seq = lane.counts.sent
            lane.counts.sent += 1
            if generation != self.generation:
                lane.counts.lost += 1
                return seq
            lane.sock_sent += 1
            lane.sent_at.append((seq, t))
            return seq

    def answer(self, text: str | bytes, received_at: float | None = None) -> StreamAnswer | None:
        d = json.loads(text)
        if "seq" not in d and "error" not in d:
            with self.lock:
                self.info.update(d)  # a message about the socket (e.g. which replica serves it), not a frame's
            return None
        sensor = d.get("sensor") or self.single
        with self.lock:
            if sensor is None or (self.single is not None and sensor != self.single):
                self.last_error = d  # e.g. bad framing: not about any frame of ours
                return None
            lane = self.lane(sensor)
            if "seq" in d:
                seq = lane.base + int(d["seq"])
            elif lane.outstanding > 0:
                seq = None  # a frame refused before it got a number (a hand's unknown sensor): answered by an error
            else:
                self.last_error = d  # e.g. the single sensor is unknown: the service closes the socket next
                return None
            if seq is not None:
                # A lane answers in seq order and drops its oldest frames: frames before this one that got no answer
                # were dropped, even when this answer (an error answer) carries no "dropped" count.
                gap = int(d["seq"]) - lane.sock_answered - lane.sock_dropped
                if gap > 0:
                    lane.counts.dropped += gap
                    lane.sock_dropped += gap
            lane.counts.answered += 1
            lane.sock_answered += 1
            if d.get("dropped") is not None and int(d["dropped"]) > lane.sock_dropped:
                lane.counts.dropped += int(d["dropped"]) - lane.sock_dropped
                lane.sock_dropped = int(d["dropped"])
            times, sent_at = lane.sent_at, None
            if seq is None:  # answers come in order: it is the oldest frame waiting
                sent_at = times.popleft()[1] if times else None
            else:
                while times and times[0][0] < seq:  # frames the service dropped get no answer
                    times.popleft()
                if times and times[0][0] == seq:
                    sent_at = times.popleft()[1]
            return StreamAnswer.from_json(d, sensor, seq, sent_at, received_at)

    def disconnected(self, reason: str) -> None:
        """The socket is gone: what it had in flight is lost; the next socket numbers from 0 again."""
        with self.lock:
            lost = 0
            for lane in self.lanes.values():
                lost += max(0, lane.outstanding)
                lane.counts.lost += max(0, lane.outstanding)
                lane.base = lane.counts.sent
                lane.sock_sent = lane.sock_answered = lane.sock_dropped = 0
                lane.sent_at.clear()
            self.generation += 1
            self.disconnects.append(Disconnect(time.monotonic(), reason[:300], lost))

    def pending(self) -> int:
        with self.lock:
            return sum(max(0, lane.outstanding) for lane in self.lanes.values())

    def counts(self) -> dict[str, Counts]:
        with self.lock:
            return {s: Counts(**vars(lane.counts)) for s, lane in self.lanes.items()}

    def permanent(self, e: ConnectionClosed) -> TactileError | None:
        code = e.rcvd.code if e.rcvd is not None else None
        if code not in PERMANENT_CLOSE:
            return None
        err = self.last_error or {}
        kind = err.get("code") or PERMANENT_CLOSE[code]
        message = err.get("error") or f"the service closed the stream ({code})"
        cls = NotFound if kind == "not_found" else StreamClosed
        return cls(404 if cls is NotFound else code, kind, message, body=err or None)


def _reason(e: BaseException) -> str:
    code = getattr(getattr(e, "rcvd", None), "code", None)
    return f"{type(e).__name__} (close code {code}): {e}"


class _Base:
    def __init__(
        self,
        ws_base: str,
        sensors: list[str],
        single: bool,
        api_key: str | None = None,
        retries: int = 5,
        backoff_s: float = 0.1,
        max_backoff_s: float = 2.0,
        open_timeout: float = 10.0,
        answer_timeout: float = 30.0,
        ping_interval: float | None = 20.0,
        close_timeout: float = 10.0,
    ):
        self.url = ws_base.rstrip("/") + "/v1/stream" + (f"?sensor={quote(sensors[0], safe='')}" if single else "")
        self.single = single
        self.acc = _Accounting(sensors, single)
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.retries = retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.open_timeout = open_timeout
        self.answer_timeout = answer_timeout
        # None: no client keepalive pings, so a client starved of CPU never closes a healthy socket (the server pings).
        self.ping_interval = ping_interval
        self.close_timeout = close_timeout
        self._conn: tuple = (None, 0)  # (socket, its generation), replaced as one value on every reconnect
        self._closed = False

    @property
    def ws(self):
        return self._conn[0]

    def _message(self, args) -> tuple[str, bytes]:
        if self.single:
            if len(args) != 1:
                raise TypeError("a single-sensor stream: send(frame)")
            return self.acc.single, to_bytes(args[0])
        if len(args) != 2:
            raise TypeError("a hand: send(sensor, frame)")
        sensor, frame = args
        return sensor, pack(sensor, to_bytes(frame))

    def _delay(self, attempt: int) -> float:
        return min(self.max_backoff_s, self.backoff_s * 2**attempt)

    def _closed_error(self) -> StreamClosed:
        return StreamClosed(0, "closed", "the stream is closed")

    @property
    def counts(self) -> dict[str, Counts]:
        """Per sensor: sent, answered, dropped, lost (a copy)."""
        return self.acc.counts()

    @property
    def reconnects(self) -> int:
        return self.acc.reconnects

    @property
    def disconnects(self) -> list[Disconnect]:
        """Every socket of the stream that went away (not the one closed by ``close()``)."""
        return list(self.acc.disconnects)

    @property
    def info(self) -> dict:
        """Fields of the service's messages that answer no frame (merged)."""
        return dict(self.acc.info)

    def pending(self) -> int:
        """Frames sent on the current socket with no answer (nor reported drop) yet."""
        return self.acc.pending()


class Stream(_Base):
    """Sync stream (websockets' sync client). ``send(frame)`` (hand: ``send(sensor, frame)``) returns the frame's
    seq; iterating yields the answers of the frames sent so far, in order, and stops when none is outstanding.
    One thread may send while another receives."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._lock = threading.Lock()

    def _connect(self):
        from websockets.sync.client import connect

        ws = connect(
            self.url,
            open_timeout=self.open_timeout,
            max_size=None,
            additional_headers=self.headers,
            ping_interval=self.ping_interval,
            close_timeout=self.close_timeout,
        )
        return ws.__enter__()  # the connection is its own context manager (websockets >= 17.1 warns otherwise)

    def __enter__(self) -> Stream:
        try:
            self._conn = (self._connect(), self.acc.generation)
        except (*_CONNECT_ERRORS, InvalidURI) as e:
            raise StreamClosed(0, "unreachable", f"cannot open {self.url}: {e}") from e
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True
        ws, _ = self._conn
        self._conn = (None, self.acc.generation)
        if ws is not None:
            ws.close()

    def _reconnect(self, failed, cause: Exception) -> None:
        """``failed`` (a socket) went away: count its frames lost and open another, unless another thread did."""
        with self._lock:
            if self._closed:
                raise self._closed_error() from cause
            if self.ws is not failed:
                return
            self.acc.disconnected(_reason(cause))
            if isinstance(cause, ConnectionClosed):
                permanent = self.acc.permanent(cause)
                if permanent is not None:
                    self._conn = (None, self.acc.generation)
                    raise permanent
            last: Exception = cause
            for attempt in range(self.retries):
                time.sleep(self._delay(attempt))
                try:
                    self._conn = (self._connect(), self.acc.generation)
                except _CONNECT_ERRORS as e:
                    last = e
                    continue
                self.acc.reconnects += 1
                return
            self._conn = (None, self.acc.generation)
            raise StreamClosed(
                0, "unreachable", f"{self.url}: no reconnect after {self.retries} tries: {last}"
            ) from last

    def send(self, *args) -> int:
        """Send one frame; its seq. If the socket is gone the frame is lost and the stream reconnects (the next
        frame goes out on the new socket): a controller wants the newest frame, not a late one."""
        sensor, data = self._message(args)
        ws, gen = self._conn
        if ws is None:
            raise self._closed_error()
        seq = self.acc.sent(sensor, time.perf_counter(), gen)
        try:
            ws.send(data)
        except (ConnectionClosed, OSError) as e:
            self._reconnect(ws, e)
        return seq

    def recv(self, timeout: float | None = None) -> StreamAnswer | None:
        """The next answer; None on a timeout, a message about no frame, or a reconnect (in-flight frames lost)."""
        ws, _ = self._conn
        if ws is None:
            raise self._closed_error()
        try:
            text = ws.recv(timeout=timeout)
        except TimeoutError:
            return None
        except (ConnectionClosed, OSError) as e:
            self._reconnect(ws, e)
            return None
        return self.acc.answer(text, time.perf_counter())

    def __iter__(self):
        while self.pending() > 0:
            deadline = time.monotonic() + self.answer_timeout
            answer = self.recv(timeout=self.answer_timeout)
            if answer is not None:
                yield answer
            elif time.monotonic() >= deadline and self.pending() > 0:
                raise TimeoutError(f"no answer within {self.answer_timeout} s ({self.pending()} frames outstanding)")

    def drain(self) -> list[StreamAnswer]:
        """Every answer still to come for the frames sent so far."""
        return list(self)


class AsyncStream(_Base):
    """Async twin of Stream: ``async with``, ``await send(...)``, ``async for answer in stream``. One task may send
    while another receives."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._lock = asyncio.Lock()

    async def _connect(self):
        from websockets.asyncio.client import connect

        return await connect(
            self.url,
            open_timeout=self.open_timeout,
            max_size=None,
            additional_headers=self.headers,
            ping_interval=self.ping_interval,
            close_timeout=self.close_timeout,
        )

    async def __aenter__(self) -> AsyncStream:
        try:
            self._conn = (await self._connect(), self.acc.generation)
        except (*_CONNECT_ERRORS, InvalidURI) as e:
            raise StreamClosed(0, "unreachable", f"cannot open {self.url}: {e}") from e
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        self._closed = True
        ws, _ = self._conn
        self._conn = (None, self.acc.generation)
        if ws is not None:
            await ws.close()

    async def _reconnect(self, failed, cause: Exception) -> None:
        async with self._lock:
            if self._closed:
                raise self._closed_error() from cause
            if self.ws is not failed:
                return
            self.acc.disconnected(_reason(cause))
            if isinstance(cause, ConnectionClosed):
                permanent = self.acc.permanent(cause)
                if permanent is not None:
                    self._conn = (None, self.acc.generation)
                    raise permanent
            last: Exception = cause
            for attempt in range(self.retries):
                await asyncio.sleep(self._delay(attempt))
                try:
                    self._conn = (await self._connect(), self.acc.generation)
                except _CONNECT_ERRORS as e:
                    last = e
                    continue
                self.acc.reconnects += 1
                return
            self._conn = (None, self.acc.generation)
            raise StreamClosed(
                0, "unreachable", f"{self.url}: no reconnect after {self.retries} tries: {last}"
            ) from last

    async def send(self, *args) -> int:
        sensor, data = self._message(args)
        ws, gen = self._conn
        if ws is None:
            raise self._closed_error()
        seq = self.acc.sent(sensor, time.perf_counter(), gen)
        try:
            await ws.send(data)
        except (ConnectionClosed, OSError) as e:
            await self._reconnect(ws, e)
        return seq

    async def recv(self, timeout: float | None = None) -> StreamAnswer | None:
        ws, _ = self._conn
        if ws is None:
            raise self._closed_error()
        try:
            if timeout is None:
                text = await ws.recv()
            elif _TIMEOUT is not None:
                async with _TIMEOUT(timeout):  # no task per call, unlike wait_for (Python < 3.12)
                    text = await ws.recv()
            else:
                text = await asyncio.wait_for(ws.recv(), timeout)
        except (TimeoutError, asyncio.TimeoutError):
            return None
        except (ConnectionClosed, OSError) as e:
            await self._reconnect(ws, e)
            return None
        return self.acc.answer(text, time.perf_counter())

    async def __aiter__(self):
        while self.pending() > 0:
            deadline = time.monotonic() + self.answer_timeout
            answer = await self.recv(timeout=self.answer_timeout)
            if answer is not None:
                yield answer
            elif time.monotonic() >= deadline and self.pending() > 0:
                raise TimeoutError(f"no answer within {self.answer_timeout} s ({self.pending()} frames outstanding)")

    async def drain(self) -> list[StreamAnswer]:
        return [a async for a in self]
