"""Service settings, from the environment (prefix ``TACTILE_``) and the ``tactile-serve`` flags.

Every limit the service enforces on its clients lives here, so an operator can see and change all of them in
one place (see docs/service.md for the table).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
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
    # Seconds a client is told to wait (Retry-After) when a queue is full or a model is still loading.
    retry_after_s: int = Field(1, ge=1)
    # Threads for decoding and preprocessing frames (off the event loop).
    preprocess_threads: int = Field(default_factory=lambda: max(1, min(4, usable_cpus())), ge=1)

    # How often the registry polls the store for changes (hot reload), in seconds.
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
        if v is not None and not v.get_secret_value().strip():
            return None
        return v

    @model_validator(mode="after")
    def _limits_consistent(self) -> "Settings":
        if self.max_frames_per_request > self.queue_size:
            raise ValueError(
                f"max_frames_per_request ({self.max_frames_per_request}) must not exceed queue_size "
                f"({self.queue_size}): such a request could never be queued"
            )
        return self

    @property
    def api_key_configured(self) -> bool:
        return self.api_key is not None
