"""Typed answers of the service."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Trust:
    """Whether to believe one prediction (the service's FrameTrust; docs/service.md, "Trust in every answer")."""

    ood_score: float | None = None
    ood_level: str | None = None
    ood_reason: str | None = None
    white_fraction_z: float | None = None
    out_of_range: list[str] = field(default_factory=list)
    contact: bool | None = None
    contact_basis: str | None = None
    contact_score: float | None = None
    contact_reason: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: dict | None) -> Trust:
        d = dict(d or {})
        known = {k: d.pop(k) for k in list(d) if k in cls.__dataclass_fields__ and k != "extra"}
        known["out_of_range"] = list(known.get("out_of_range") or [])
        return cls(**known, extra=d)


@dataclass(frozen=True)
class FramePrediction:
    """One frame's targets (name -> value, in ``units``) and its trust fields."""

    targets: dict[str, float]
    units: dict[str, str]
    trust: Trust

    def __getitem__(self, name: str) -> float:
        return self.targets[name]


@dataclass(frozen=True)
class PredictResult:
    sensor: str
    model: str
    version: str
    units: dict[str, str]
    frames: list[FramePrediction]
    latency_ms: float
    raw: dict = field(repr=False, default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)

    def __getitem__(self, i: int) -> FramePrediction:
        return self.frames[i]

    @classmethod
    def from_json(cls, d: dict) -> PredictResult:
        units = dict(d.get("units") or {})
        preds = d.get("predictions") or []
        trusts = d.get("trust") or [None] * len(preds)
        return cls(
            sensor=d["sensor"],
            model=d["model"],
            version=str(d["version"]),
            units=units,
            frames=[FramePrediction(dict(p), units, Trust.from_json(t)) for p, t in zip(preds, trusts)],
            latency_ms=float(d.get("latency_ms") or 0.0),
            raw=d,
        )


@dataclass(frozen=True)
class Health:
    """``GET /v2/health/ready``: ``ready`` False (a 503) is an answer, not an error."""

    ready: bool
    status: int
    models: list[dict]
    loading: list[str]
    failed: list[str]
    seconds_to_ready: float | None = None
    error: str | None = None

    @classmethod
    def from_json(cls, d: dict, status: int) -> Health:
        return cls(
            ready=bool(d.get("ready")),
            status=status,
            models=list(d.get("models") or []),
            loading=list(d.get("loading") or []),
            failed=list(d.get("failed") or []),
            seconds_to_ready=d.get("seconds_to_ready"),
            error=d.get("error"),
        )


_META = ("seq", "sensor", "model", "version", "trust", "latency_ms", "dropped", "error", "code", "replica")


@dataclass(frozen=True)
class StreamAnswer:
    """One stream answer. ``seq`` counts the sensor's frames over every socket of the stream (reconnects included);
    ``socket_seq`` is the service's own number on the current socket. An error answer has ``error`` and ``code``."""

    sensor: str
    seq: int | None
    socket_seq: int | None
    model: str | None
    version: str | None
    targets: dict[str, float]
    trust: Trust | None
    latency_ms: float | None
    dropped: int | None
    error: str | None = None
    code: str | None = None
    sent_at: float | None = None  # time.perf_counter() just before the frame was sent
    received_at: float | None = None  # time.perf_counter() when its answer arrived
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def rtt_ms(self) -> float | None:
        """End to end on the client: from just before the frame was sent to the arrival of its answer."""
        if self.sent_at is None or self.received_at is None:
            return None
        return (self.received_at - self.sent_at) * 1000.0

    @classmethod
    def from_json(
        cls, d: dict, sensor: str, seq: int | None, sent_at: float | None = None, received_at: float | None = None
    ) -> StreamAnswer:
        return cls(
            sensor=d.get("sensor") or sensor,
            seq=seq,
            socket_seq=d.get("seq"),
            model=d.get("model"),
            version=None if d.get("version") is None else str(d["version"]),
            # Targets are the numbers beside the known fields (a field the service adds later is not a target).
            targets={
                k: v for k, v in d.items() if k not in _META and isinstance(v, (int, float)) and not isinstance(v, bool)
            },
            trust=Trust.from_json(d["trust"]) if "trust" in d else None,
            latency_ms=d.get("latency_ms"),
            dropped=d.get("dropped"),
            error=d.get("error"),
            code=d.get("code"),
            sent_at=sent_at,
            received_at=received_at,
            raw=d,
        )
