"""WebSocket streams: ``WS /v1/stream?sensor=ID`` (one fingertip) and ``WS /v1/stream`` (a hand, one socket).

Protocol (service/routers/stream.py): every frame gets a ``seq`` (per sensor, per socket, from 0) and one JSON answer
in ``seq`` order; when the service's buffer for a sensor is full it drops the oldest frame and ``dropped`` counts the
sensor's drops on that socket so far. So per socket ``answered + dropped == sent``.

This client keeps, per sensor and over every socket of the stream, ``sent``, ``answered``, ``dropped`` and ``lost``.
If the socket drops, it reconnects (bounded retries, exponential backoff); the frames in flight at the drop (sent,
neither answered nor reported dropped) count as ``lost``. ``StreamAnswer.seq`` keeps counting across reconnects.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from dataclasses import dataclass
from urllib.parse import quote

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from tactile_client.errors import NotFound, StreamClosed, TactileError
from tactile_client.frames import to_bytes
from tactile_client.framing import pack
from tactile_client.results import StreamAnswer

PERMANENT_CLOSE = {1008: "policy", 1009: "message_too_big"}  # the service closed for a reason a retry does not fix
_CONNECT_ERRORS = (OSError, InvalidHandshake, TimeoutError, asyncio.TimeoutError)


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

    @property
    def outstanding(self) -> int:
        return self.sock_sent - self.sock_answered - self.sock_dropped


class _Accounting:
    def __init__(self, sensors: list[str], single: bool):
        if not sensors:
            raise ValueError("a stream needs at least one sensor")
        self.single = sensors[0] if single else None
        self.lanes: dict[str, _Lane] = {s: _Lane(Counts()) for s in sensors}
        self.lock = threading.Lock()
        self.reconnects = 0
        self.last_error: dict | None = None

    def lane(self, sensor: str) -> _Lane:
        if sensor not in self.lanes:
            self.lanes[sensor] = _Lane(Counts())
        return self.lanes[sensor]

    def sent(self, sensor: str) -> None:
        with self.lock:
            lane = self.lane(sensor)
            lane.counts.sent += 1
            lane.sock_sent += 1

    def answer(self, text: str | bytes) -> StreamAnswer | None:
        d = json.loads(text)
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
            lane.counts.answered += 1
            lane.sock_answered += 1
            if d.get("dropped") is not None and int(d["dropped"]) > lane.sock_dropped:
                lane.counts.dropped += int(d["dropped"]) - lane.sock_dropped
                lane.sock_dropped = int(d["dropped"])
            return StreamAnswer.from_json(d, sensor, seq)

    def disconnected(self) -> None:
        """The socket is gone: what it had in flight is lost; the next socket numbers from 0 again."""
        with self.lock:
            for lane in self.lanes.values():
                lane.counts.lost += max(0, lane.outstanding)
                lane.base = lane.counts.sent
                lane.sock_sent = lane.sock_answered = lane.sock_dropped = 0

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
        self.ws = None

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

    @property
    def counts(self) -> dict[str, Counts]:
        """Per sensor: sent, answered, dropped, lost (a copy)."""
        return self.acc.counts()

    @property
    def reconnects(self) -> int:
        return self.acc.reconnects

    def pending(self) -> int:
        """Frames sent on the current socket with no answer (nor reported drop) yet."""
        return self.acc.pending()


class Stream(_Base):
    """Sync stream (websockets' sync client). ``send(frame)`` (hand: ``send(sensor, frame)``); iterating yields the
    answers of the frames sent so far, in order, and stops when none is outstanding."""

    def _connect(self):
        from websockets.sync.client import connect

        ws = connect(self.url, open_timeout=self.open_timeout, max_size=None, additional_headers=self.headers)
        return ws.__enter__()  # the connection is its own context manager (websockets >= 17.1 warns otherwise)

    def __enter__(self) -> Stream:
        try:
            self.ws = self._connect()
        except (*_CONNECT_ERRORS, InvalidURI) as e:
            raise StreamClosed(0, "unreachable", f"cannot open {self.url}: {e}") from e
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.ws is not None:
            self.ws.close()
            self.ws = None

    def _reconnect(self, cause: ConnectionClosed | Exception) -> None:
        self.acc.disconnected()
        if isinstance(cause, ConnectionClosed):
            permanent = self.acc.permanent(cause)
            if permanent is not None:
                raise permanent
        last: Exception = cause
        for attempt in range(self.retries):
            time.sleep(self._delay(attempt))
            try:
                self.ws = self._connect()
            except _CONNECT_ERRORS as e:
                last = e
                continue
            self.acc.reconnects += 1
            return
        self.ws = None
        raise StreamClosed(0, "unreachable", f"{self.url}: no reconnect after {self.retries} tries: {last}") from last

    def send(self, *args) -> None:
        sensor, data = self._message(args)
        if self.ws is None:
            raise StreamClosed(0, "closed", "the stream is closed")
        try:
            self.ws.send(data)
        except (ConnectionClosed, OSError) as e:
            self._reconnect(e)
            self.ws.send(data)
        self.acc.sent(sensor)

    def recv(self, timeout: float | None = None) -> StreamAnswer | None:
        """The next answer; None on a timeout, a message about no frame, or a reconnect (in-flight frames lost)."""
        if self.ws is None:
            raise StreamClosed(0, "closed", "the stream is closed")
        try:
            text = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return None
        except (ConnectionClosed, OSError) as e:
            self._reconnect(e)
            return None
        return self.acc.answer(text)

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
    """Async twin of Stream: ``async with``, ``await send(...)``, ``async for answer in stream``."""

    async def _connect(self):
        from websockets.asyncio.client import connect

        return await connect(self.url, open_timeout=self.open_timeout, max_size=None, additional_headers=self.headers)

    async def __aenter__(self) -> AsyncStream:
        try:
            self.ws = await self._connect()
        except (*_CONNECT_ERRORS, InvalidURI) as e:
            raise StreamClosed(0, "unreachable", f"cannot open {self.url}: {e}") from e
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
            self.ws = None

    async def _reconnect(self, cause: Exception) -> None:
        self.acc.disconnected()
        if isinstance(cause, ConnectionClosed):
            permanent = self.acc.permanent(cause)
            if permanent is not None:
                raise permanent
        last: Exception = cause
        for attempt in range(self.retries):
            await asyncio.sleep(self._delay(attempt))
            try:
                self.ws = await self._connect()
            except _CONNECT_ERRORS as e:
                last = e
                continue
            self.acc.reconnects += 1
            return
        self.ws = None
        raise StreamClosed(0, "unreachable", f"{self.url}: no reconnect after {self.retries} tries: {last}") from last

    async def send(self, *args) -> None:
        sensor, data = self._message(args)
        if self.ws is None:
            raise StreamClosed(0, "closed", "the stream is closed")
        try:
            await self.ws.send(data)
        except (ConnectionClosed, OSError) as e:
            await self._reconnect(e)
            await self.ws.send(data)
        self.acc.sent(sensor)

    async def recv(self, timeout: float | None = None) -> StreamAnswer | None:
        if self.ws is None:
            raise StreamClosed(0, "closed", "the stream is closed")
        try:
            text = await asyncio.wait_for(self.ws.recv(), timeout)
        except (TimeoutError, asyncio.TimeoutError):
            return None
        except (ConnectionClosed, OSError) as e:
            await self._reconnect(e)
            return None
        return self.acc.answer(text)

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
