"""Writing simulated fingertips as sensor folders in the Bristol layout.

``DIR/<sensor_id>/`` gets ``targets_images.csv``, ``processed_images/image_<k>.png`` (k from 1),
``processed_image_params.json``, ``collect_params.json`` (pose, shear and force ranges) and
``sensor.json`` (the :class:`~tactile.sim.model.Fingertip`, which reproduces the frames).

Determinism: every random stream is seeded from ``(seed, sensor index, purpose[, chunk])``, and frames
are rendered in fixed chunks, so the bytes do not depend on the number of worker processes. A folder is
written under a ``.partial`` name and renamed when complete: an interrupted run leaves no half folder.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_all_start_methods, get_context
from pathlib import Path

import numpy as np

from tactile.sim.hand import hand_fingertip
from tactile.sim.model import (
    FORCE_NOISE_N,
    POSE_LLIMS,
    POSE_ULIMS,
    SHEAR_LLIMS,
    SHEAR_ULIMS,
    SIM_MODEL_VERSION,
    Fingertip,
    SimError,
    contact_forces,
    force_bounds,
    pin_lattice,
    sample_poses,
)

# Frames per render task; part of the seeding, so it is a constant, not a tuning knob.
CHUNK = 50
CSV_COLUMNS = (
    "sensor_image",
    "pose_x",
    "pose_y",
    "pose_z",
    "pose_Rx",
    "pose_Ry",
    "pose_Rz",
    "shear_x",
    "shear_y",
    "shear_z",
    "shear_Rx",
    "shear_Ry",
    "shear_Rz",
    "force_x",
    "force_y",
    "force_z",
)
# Virtual raw camera the processed crop is cut from (the real sets come from 640x480 webcams).
RAW_CAMERA = (640, 480)


@dataclass
class GenerateResult:
    folders: list[Path]
    frames: int
    seconds: float  # wall clock
    cpu_seconds: float = 0.0  # CPU time of this process and the render workers together

    @property
    def cpu_ms_per_frame(self) -> float:
        return 1000.0 * self.cpu_seconds / self.frames if self.frames else 0.0

    @property
    def rate(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


def _encode_png(frame: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", frame)
    if not ok:
        raise SimError("could not encode a frame as PNG")
    return buf.tobytes()


def _render_chunk(tip: Fingertip, poses: np.ndarray, seed: list[int], image_dir: str, first: int) -> tuple[int, float]:
    """Render and write frames ``first + 1 .. first + len(poses)``; runs in a worker process.

    Returns the number of frames and the CPU seconds they took.
    """
    from tactile.sim.render import render_frames

    cpu0 = time.process_time()
    frames = render_frames(tip, poses, np.random.default_rng(seed))
    for k, frame in enumerate(frames):
        with open(os.path.join(image_dir, f"image_{first + k + 1}.png"), "wb") as f:
            f.write(_encode_png(frame))
    return len(frames), time.process_time() - cpu0


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # parallelism comes from the processes


def _draw_fingertips(n: int, seed: int, spread: float, prefix: str, workers: int, progress: bool) -> list[Fingertip]:
    """``hand_fingertips(n, seed, spread, prefix)``, drawn in ``workers`` processes.

    Each fingertip comes from its own stream, so the list does not depend on the number of workers. Drawing is
    worth spreading: every fingertip calibrates its pin radius with a few renders, about 0.3 s a fingertip, so
    5000 of them took 26 min on one core before their frames were rendered.
    """
    from tqdm import tqdm

    workers = min(workers, n // 8)  # a few fingertips do not pay for starting worker processes

    def collect(drawn) -> list[Fingertip]:  # in order: the list is the hand's, fingertip i at index i
        with tqdm(drawn, total=n, desc="drawing fingertips", unit="tip", disable=not (progress and n >= 100)) as bar:
            return list(bar)

    if workers <= 1:
        return collect(hand_fingertip(i, seed, spread, prefix) for i in range(n))
    with ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(), initializer=_worker_init) as pool:
        futures = [pool.submit(hand_fingertip, i, seed, spread, prefix) for i in range(n)]
        try:
            return collect(fut.result() for fut in futures)
        except BaseException:  # a failed fingertip or Ctrl-C: do not draw the thousands still queued
            for fut in futures:
                fut.cancel()
            raise


def _pool_context():
    """Workers from a fresh fork server, never forked from this process: it has run OpenCV (the fingertip
    calibration renders), and forking a process whose OpenCV thread pool is live can deadlock."""
    methods = get_all_start_methods()
    if "forkserver" in methods:
        ctx = get_context("forkserver")
        ctx.set_forkserver_preload(["tactile.sim.generate", "tactile.sim.render"])
        return ctx
    return get_context("spawn")


def _fmt(v: float) -> str:
    return "0" if v == 0 else f"{v:.6f}"


def _write_labels(path: Path, poses: np.ndarray, forces: np.ndarray) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for k, (p, f) in enumerate(zip(poses.tolist(), forces.tolist())):
        z, rx, ry, sx, sy, rz = p
        w.writerow(
            [
                f"image_{k + 1}.png",
                "0",
                "0",
                _fmt(z),
                _fmt(rx),
                _fmt(ry),
                "0",
                _fmt(sx),
                _fmt(sy),
                "0",
                "0",
                "0",
                _fmt(rz),
                _fmt(f[0]),
                _fmt(f[1]),
                _fmt(f[2]),
            ]
        )
    path.write_text(buf.getvalue())


def _write_sidecars(folder: Path, tip: Fingertip, generator: dict) -> None:
    f_lo, f_hi = force_bounds(tip)
    collect = {
        "pose_llims": list(POSE_LLIMS),
        "pose_ulims": list(POSE_ULIMS),
        "shear_llims": list(SHEAR_LLIMS),
        "shear_ulims": list(SHEAR_ULIMS),
        "force_llims": f_lo,
        "force_ulims": f_hi,
        "sample_disk": True,
        "sort": False,
    }
    x0 = (RAW_CAMERA[0] - tip.frame_width) // 2
    y0 = (RAW_CAMERA[1] - tip.frame_height) // 2
    processed = {
        "type": "sim",
        "gray": True,
        "bbox": [x0, y0, x0 + tip.frame_width, y0 + tip.frame_height],
        "thresh": list(tip.thresh),
        "circle_mask_radius": round(tip.circle_mask_radius, 3),
    }
    sensor = tip.model_dump(mode="json")
    sensor["derived"] = {
        "n_pins_lattice": tip.n_pins,
        "n_pins_rendered": int(len(pin_lattice(tip)["u"])),
        "force_llims": f_lo,
        "force_ulims": f_hi,
        "force_label_noise_n": FORCE_NOISE_N,
        "frames_are": "processed: adaptive threshold + circle mask already applied (0/255 only)",
    }
    sensor["generator"] = generator
    for name, obj in (
        ("collect_params.json", collect),
        ("processed_image_params.json", processed),
        ("sensor.json", sensor),
    ):
        (folder / name).write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def generate(
    out: str | Path,
    n_sensors: int = 5,
    per_sensor: int = 400,
    seed: int = 0,
    spread: float = 1.0,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    prefix: str = "sim_tip",
    tips: list[Fingertip] | None = None,
) -> GenerateResult:
    """Write ``n_sensors`` simulated fingertips with ``per_sensor`` labelled frames each under ``out``.

    ``tips`` replaces the drawn fingertips (e.g. ones read back from ``sensor.json``). ``workers``
    defaults to the CPU count; the output bytes do not depend on it.
    """
    t0, cpu0 = time.perf_counter(), time.process_time()
    worker_cpu = 0.0
    if per_sensor < 1:
        raise SimError(f"--per-sensor must be >= 1, got {per_sensor}")
    if tips is None and n_sensors < 1:
        raise SimError(f"--sensors must be >= 1, got {n_sensors}")
    if tips is None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", prefix):
        raise SimError(f"--prefix {prefix!r} must be a plain folder name (letters, digits, '_', '.', '-')")
    ids = [t.id for t in tips] if tips is not None else [f"{prefix}_{i}" for i in range(n_sensors)]
    if len(set(ids)) != len(ids):
        raise SimError("fingertip ids must be unique")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SimError(f"{out} exists and is not a directory")
    finals = [out / i for i in ids]
    existing = [str(p) for p in finals if p.exists()]
    if existing and not overwrite:
        raise SimError(f"{', '.join(existing)} already exist(s); pass --overwrite to replace")
    workers = max(1, min(os.cpu_count() or 1, 8) if workers is None else workers)
    if tips is None:
        tips = _draw_fingertips(n_sensors, seed, spread, prefix, workers, progress)
    out.mkdir(parents=True, exist_ok=True)

    partials = [out / f".{t.id}.partial" for t in tips]
    plans = []  # (sensor index, pose chunk, seed, image dir, first index)
    labels = []
    for i, (tip, part) in enumerate(zip(tips, partials)):
        if part.exists():
            shutil.rmtree(part)  # leftover of an interrupted run
        (part / "processed_images").mkdir(parents=True)
        poses = sample_poses(np.random.default_rng([seed, i, 1]), per_sensor)
        f_lo, f_hi = force_bounds(tip)
        noise = FORCE_NOISE_N * np.random.default_rng([seed, i, 2]).standard_normal((per_sensor, 3))
        forces = np.clip(contact_forces(tip, poses) + noise, f_lo, f_hi)
        labels.append((poses, forces))
        for start in range(0, per_sensor, CHUNK):
            plans.append((i, poses[start : start + CHUNK], [seed, i, 3, start], str(part / "processed_images"), start))

    workers = min(workers, len(plans))  # a tiny run does not pay for starting worker processes
    remaining = [sum(1 for p in plans if p[0] == i) for i in range(len(tips))]
    total = len(tips) * per_sensor
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="tactile-sim", unit="frame", dynamic_ncols=True)

    def finish(i: int) -> None:
        tip, part = tips[i], partials[i]
        _write_labels(part / "targets_images.csv", *labels[i])
        _write_sidecars(
            part,
            tip,
            {
                "tool": "tactile-sim",
                "model_version": SIM_MODEL_VERSION,
                "seed": seed,
                "index": i,
                "per_sensor": per_sensor,
                "spread": spread,
            },
        )
        if finals[i].exists():
            shutil.rmtree(finals[i])
        part.rename(finals[i])

    try:
        if workers == 1:
            for i, poses, s, d, first in plans:
                n, _ = _render_chunk(tips[i], poses, s, d, first)
                if bar:
                    bar.update(n)
                remaining[i] -= 1
                if remaining[i] == 0:
                    finish(i)
        else:
            with ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(), initializer=_worker_init) as pool:
                pending = {
                    pool.submit(_render_chunk, tips[i], poses, s, d, first): i for i, poses, s, d, first in plans
                }
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        i = pending.pop(fut)
                        n, cpu = fut.result()
                        worker_cpu += cpu
                        if bar:
                            bar.update(n)
                        remaining[i] -= 1
                        if remaining[i] == 0:
                            finish(i)
    finally:
        if bar:
            bar.close()
        for part in partials:
            if part.exists():
                shutil.rmtree(part, ignore_errors=True)
    return GenerateResult(finals, total, time.perf_counter() - t0, time.process_time() - cpu0 + worker_cpu)
