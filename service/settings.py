"""Service settings, from the environment (prefix ``TACTILE_``) and the ``tactile-serve`` flags.

Every limit the service enforces on its clients lives here, so an operator can see and change all of them in
one place (see docs/service.md for the table).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, PrivateAttr, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MiB = 1024 * 1024


def usable_cpus() -> int:
    """The CPUs this process may run on (a container's or taskset's limit, not the host's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def default_store_dir() -> Path:
    """The store used when neither ``--store`` nor ``TACTILE_STORE`` is given: the store library's default, so
    ``tactile-train``, ``tactile-store`` and ``tactile-serve`` find the same one wherever they are started."""
    from model_store import default_root

    return default_root()


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TACTILE_", extra="ignore", frozen=True)
    _api_key_stripped: bool = PrivateAttr(False)

    # Where the model store lives (TACTILE_STORE).
    store: Path = Field(default_factory=default_store_dir)
    # The key mutating endpoints require (TACTILE_API_KEY). Unset or empty: they refuse.
    api_key: SecretStr | None = None

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)

    # Seed an empty store from this checkpoint folder (model.safetensors + manifest.json + sensors.json).
    default_model_dir: Path = Field(default_factory=lambda: Path(__file__).resolve().parent / "default_model")
    default_model_name: str = "default"
    # Further shipped checkpoints an empty store is seeded with beside the default, name -> folder (same layout):
    # "tactip", the real-TacTip generalist (sim + real cr_tactip; its sensors.json binds cr_tactip to it).
    # A missing folder is skipped with a warning. TACTILE_SHIPPED_MODELS='{}' seeds the default alone.
    shipped_models: dict[str, Path] = Field(
        default_factory=lambda: {"tactip": Path(__file__).resolve().parent / "tactip_model"}
    )
    # Which aliases of every model in the store are kept loaded (besides what sensors point at).
    serve_aliases: tuple[str, ...] = ("production", "latest")

    # Request limits.
    max_frames_per_request: int = Field(64, ge=1)
    max_frame_bytes: int = Field(8 * MiB, ge=64)
    max_frame_side: int = Field(4096, ge=8)
    max_body_bytes: int = Field(64 * MiB, ge=1024)
    # Checkpoint uploads are bigger than frame batches (a ViT-B is ~350 MB).
    max_upload_bytes: int = Field(2048 * MiB, ge=1024)
    max_sample_frames: int = Field(64, ge=1)

    # Dynamic batching, one batcher per loaded model.
    max_batch_size: int = Field(32, ge=1)
    max_batch_wait_ms: float = Field(2.0, ge=0)
    queue_size: int = Field(256, ge=1)
    # While fingertips stream, an HTTP batch is cut to what the model runs in this many ms (0: never cut). With the
    # default model a 32-frame batch takes ~40 ms, and a fingertip frame waited behind it; 10 ms took the rig beside
    # two 64-frame HTTP clients from 40-52 % of its frames answered to 78-95 % (runs at different times; see
    # docs/performance.md).
    stream_batch_budget_ms: float = Field(10.0, ge=0)
    # Inference requests being received, decoded or queued at once; more get 503 before their body is read.
    # 64 is 8x the closed-loop clients that saturate the 2-core box, so ordinary load never meets it, while a
    # flood's extra requests cost the event loop only their headers.
    max_inflight_requests: int = Field(64, ge=1)
    # Of those, at most this many from one client address: half, so one client (a slowloris holding its bodies
    # back until TACTILE_BODY_TIMEOUT_S cuts them off, or a runaway script) leaves the other half to everyone else.
    max_inflight_requests_per_client: int = Field(32, ge=1)
    # Bytes of inference request bodies being received or decoded at once, over the whole process (from each
    # request's Content-Length, or counted as a chunked body arrives). Beyond it a new inference request gets 503
    # overloaded with Retry-After before its body is read. 256 MiB is 32 full 8 MiB frames, or 4x the largest
    # single body: ordinary clients (a 64-frame batch of camera PNGs is ~20 MB) never meet it, while twelve hand
    # sockets' worth of 8 MiB frames (which took RSS from 0.79 to 2.08 GiB on 83b99ae) cannot all be held at once.
    max_inflight_body_bytes: int = Field(256 * MiB, ge=MiB)
    # Decoded pixels per frame and per request, checked from the PNG/JPEG header before anything is decoded.
    # Decoding costs ~3 ns of CPU a pixel on the 2-core box (64 x 4096^2 black PNGs: 3.1 s, and a 60 Hz stream
    # beside them dropped 61 % of its frames). 4 MP per frame is twice a 1080p camera; 32 MP per request is 64
    # frames at half a megapixel (~0.1 s of decoding), and 100 VGA TacTip frames.
    max_frame_pixels: int = Field(4 * 1024 * 1024, ge=64)
    max_request_pixels: int = Field(32 * 1024 * 1024, ge=64)

    # Connection timeouts (uvicorn runs the HTTP protocol; see service/cli.py). A connection that has not sent a
    # complete request head this long after it opened (or after its previous response) is answered 408 and closed:
    # 10 s is far beyond any real client on a LAN, and bounds what a slowloris holds.
    header_timeout_s: float = Field(10.0, gt=0)
    # The longest wait for the next piece of a request body; beyond it the request is answered 408 and its
    # admission slot is freed. A real client sends its body right after the headers.
    body_timeout_s: float = Field(10.0, gt=0)
    # Below this average rate (after the first body_timeout_s, which is free) a body is answered 408 too, so a
    # client trickling a byte every few seconds cannot hold a slot. 32 KiB/s is 1/30 of a 1 Mbit/s link.
    body_min_rate_bytes_s: float = Field(32 * 1024.0, ge=0)
    # An idle keep-alive connection is closed after this many seconds (uvicorn's timeout_keep_alive, same default).
    idle_timeout_s: float = Field(5.0, gt=0)
    # Open connections (HTTP and WebSocket) at once; a connection beyond is answered 503 and closed at once, before
    # the process runs out of file descriptors. Unset: the process's RLIMIT_NOFILE minus fd_reserve, so store
    # reads, hot reloads and model loads always find a descriptor (at `ulimit -n 1024`: 896 connections).
    max_connections: int | None = Field(None, ge=1)
    # File descriptors kept for the store, the model files, logs and the calibration worker. 128 is several times
    # what a hot reload of a model with a dozen sensors opens at once.
    fd_reserve: int = Field(128, ge=16)
    # Open stream sockets (WebSocket), in all and per client address; a socket beyond is accepted and closed at once
    # with 1013 (try again later) and a reason saying which limit. A five-fingertip hand uses one socket (or five);
    # 64 per address leaves a lab's rigs room, 256 in all keeps the event loop's per-socket work bounded.
    ws_max_connections: int = Field(256, ge=1)
    ws_max_connections_per_client: int = Field(64, ge=1)

    # DNS rebinding: the Host names served (any port), and the Origin hosts a WebSocket may come from (no Origin is
    # always allowed: non-browser clients send none). Unset: a connection that arrives on a loopback address
    # (127.0.0.0/8, ::1; always so for the default 127.0.0.1 bind) is served only under a loopback name (localhost,
    # 127.0.0.1, [::1]) and streams only from a loopback Origin, because a web page whose name resolves to 127.0.0.1
    # must not reach the service through a browser on the same machine; other connections: any. "*" allows any.
    allowed_hosts: tuple[str, ...] | None = None
    allowed_origins: tuple[str, ...] | None = None

    # Seconds a client is told to wait (Retry-After) when a queue is full or a model is still loading.
    retry_after_s: int = Field(1, ge=1)
    # Threads for decoding and preprocessing frames (off the event loop).
    preprocess_threads: int = Field(default_factory=lambda: max(1, min(4, usable_cpus())), ge=1)

    # Calibration adapters kept resident per served backbone, in MiB (0: no limit); beyond it the least recently used
    # adapter with no frames in flight is evicted and reloaded on its next frame. A CNN head/BN adapter is a few KB
    # and a TacViT-Ti LoRA r 8 about 0.3 MB, so 256 MiB holds hundreds of fingertips.
    adapter_memory_mib: float = Field(256.0, ge=0)
    # Safe promotion (service/promotion.py): a served reference moves to a newer version only if that version's
    # held-back score on the same validation frames is at most this fraction worse (0.05: 5 %, within the run-to-run
    # spread of a retraining on the same data; a real regression is larger). None: no check. A rollback to an older
    # version is never refused.
    promotion_tolerance: float | None = Field(0.05, ge=0)
    # How often the serving table polls the store for changes (hot reload), in seconds.
    reload_poll_s: float = Field(1.0, gt=0)
    # A replaced model keeps its batcher this long so requests already routed to it finish.
    unload_grace_s: float = Field(5.0, ge=0)

    # WebSocket streaming.
    ws_pending_frames: int = Field(2, ge=1)
    ws_max_message_bytes: int = Field(8 * MiB + 256, ge=64)
    # Outgoing answers buffered per socket before the socket stops taking frames (then frames are dropped).
    ws_send_buffer: int = Field(64, ge=1)
    ws_max_sensors_per_socket: int = Field(16, ge=1)
    # permessage-deflate on stream sockets. Off: frames are PNG/JPEG (already compressed) and answers are ~200 bytes,
    # so zlib on every message only costs the event loop CPU (profiled: a few % of it at 300 frames/s).
    ws_per_message_deflate: bool = False
    # Frames per second one sensor of a socket may send (0 = no limit). Beyond it the service stops reading that
    # socket for a moment: TCP back-pressure slows the sender, nothing is dropped or lost, and a flooding client
    # costs neither its own CPU nor the event loop's. 250 is 4x a 60 Hz rig; a burst of a quarter second is free.
    ws_max_fps_per_sensor: float = Field(250.0, ge=0)

    # The live view (GET /ui, WS /v1/watch; service/watch.py). Viewers get each sensor's latest prediction at most
    # watch_max_hz times a second (newer ones replace unsent older ones: a slow viewer drops, the serving path never
    # waits) and its preprocessed frame, downsampled to watch_thumbnail_px, at most watch_thumbnail_hz (0: none).
    # Off by default, ui_require_key makes /v1/watch and the page's own data need the API key; without it anyone who
    # can reach the port sees sensor ids, predictions, trust, versions and frames.
    ui_require_key: bool = False
    watch_max_hz: float = Field(20.0, gt=0, le=100)
    watch_thumbnail_hz: float = Field(5.0, ge=0, le=30)
    watch_thumbnail_px: int = Field(64, ge=8, le=256)
    watch_max_viewers: int = Field(16, ge=1)

    # Serving speed (docs/performance.md): fp32, bf16 (autocast) or bf16-weights (a bf16 copy of the model, the
    # fastest on AMX CPUs); channels_last for CNNs; torch.compile of the serving copy (slower start, see the doc).
    precision: Literal["fp32", "bf16", "bf16-weights"] = "fp32"
    # On by default: exact to float32 rounding (it only reorders sums) and 1.6x the default CNN's answers/s with
    # the five-fingertip rig (161 -> 255 frames/s on an idle 2-core box); a no-op for TacViT.
    channels_last: bool = True
    compile: bool = False
    # torch intra-op threads for the model. Default: one core fewer than the process may use (at least one), so the
    # event loop, frame decoding and the clients on the same box keep a core: on the 2-core box one thread gave the
    # default model 1.0-1.35x the HTTP frames/s and 25-43 % of the rig's p50 of torch's one-per-core default, whose
    # OpenMP threads wait on each other at every op when another thread holds a core (docs/performance.md).
    torch_threads: int = Field(default_factory=lambda: max(1, usable_cpus() - 1), ge=1)

    # Calibration of a new fingertip (POST /v1/sensors/{id}/calibrations): jobs waiting beyond the one running,
    # frames per upload, the time one job may take, and the worker process's priority and torch threads (one
    # thread, niced: serving keeps its latency while a job runs).
    calibration_queue_size: int = Field(4, ge=1)
    calibration_min_frames: int = Field(10, ge=4)
    calibration_max_frames: int = Field(1000, ge=4)
    calibration_time_budget_s: float = Field(300.0, gt=0)
    calibration_niceness: int = Field(10, ge=0, le=19)
    calibration_threads: int = Field(1, ge=1)

    log_level: str = "INFO"
    log_json: bool = True

    @field_validator("api_key")
    @classmethod
    def _empty_key_is_none(cls, v: SecretStr | None) -> SecretStr | None:
        # compose files pass TACTILE_API_KEY="" when the operator set nothing: that means "no key", not "the empty key".
        if v is None or not v.get_secret_value().strip():
            return None
        # A key read from a file or a heredoc often ends in a newline, which no client sends (and an HTTP header
        # cannot carry), so it could never match: surrounding whitespace is not part of the key.
        return SecretStr(v.get_secret_value().strip())

    @model_validator(mode="wrap")
    @classmethod
    def _note_stripped_key(cls, data, handler):
        raw = data.get("api_key") if isinstance(data, dict) else None
        if isinstance(raw, SecretStr):
            raw = raw.get_secret_value()
        out = handler(data)
        out._api_key_stripped = isinstance(raw, str) and bool(raw.strip()) and raw != raw.strip()
        return out

    @property
    def api_key_was_stripped(self) -> bool:
        """The key as given had surrounding whitespace, which was removed (start-up warns)."""
        return self._api_key_stripped

    @model_validator(mode="after")
    def _limits_consistent(self) -> Settings:
        if self.max_frames_per_request > self.queue_size:
            raise ValueError(
                f"max_frames_per_request ({self.max_frames_per_request}) must not exceed queue_size "
                f"({self.queue_size}): such a request could never be queued"
            )
        return self

    @property
    def api_key_configured(self) -> bool:
        return self.api_key is not None

    def connection_limit(self) -> int:
        """Open connections at once: ``max_connections``, else RLIMIT_NOFILE minus ``fd_reserve`` (at least 16)."""
        if self.max_connections is not None:
            return self.max_connections
        try:
            import resource

            soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
            if soft == resource.RLIM_INFINITY or soft <= 0:
                soft = 65536
        except (ImportError, OSError, ValueError):
            soft = 1024
        return max(16, soft - self.fd_reserve)
