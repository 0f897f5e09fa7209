"""``tactile-rig``: a hand of fingertips streaming to a running ``tactile-serve``, through ``tactile_client``.

What each fingertip sends: by default the simulated hand; ``--frames DIR`` a folder of real frames (a Bristol-layout
folder, whose CSV gives the ground truth, or any folder of PNG/JPEG images), cycled through; ``--camera N`` the live
frames of OpenCV camera N.

Each simulated fingertip of the simulated hand (``tactile.sim.hand_fingertips``, the same seed as the default model's
training data, so ids and fingertips match ``sim_tip_0`` ...) presses, tilts and slides on a smooth loop of
contact states. Frames are rendered and PNG-encoded before streaming starts (rendering live would compete
with the server for the same cores), then sent at a fixed rate per fingertip over WebSocket: one hand socket
with the documented framing (``--mode hand``) or one socket per fingertip (``--mode sockets``). A live table
shows each fingertip's predictions against ground truth and end-to-end latency percentiles; the summary
(also ``--json FILE``) gives sent / answered / dropped / lost counts.

Latency is end to end on the client: from just before a frame is sent to the arrival of its answer
(``StreamAnswer.rtt_ms``). The streams reconnect when a socket drops; the frames it had in flight count as lost.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import re
import threading
import time
from contextlib import AsyncExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from tactile_client import AsyncTactileClient, StreamAnswer, TactileClient, TactileError

app = typer.Typer(add_completion=False, help=__doc__.split("\n\n")[0])

SHOWN_TARGETS = ("z", "Rx", "Ry", "Fz")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MAX_FOLDER_FRAMES = 10_000  # frames read from one --frames folder (the first ones, in order): bounds the memory


@dataclass
class Fingertip:
    """One streamed fingertip: pre-encoded frames of its contact loop and their ground truth."""

    sensor: str
    frames: list[bytes]
    truth: list[dict[str, float]]  # per frame, the targets known (empty dicts: no ground truth)
    feed: object = None  # a CameraFeed: send its newest frame instead of ``frames``
    offset: int = 0  # where in ``frames`` this fingertip starts (fingertips sharing a folder start apart)
    sent: int = 0
    answered: int = 0
    errors: int = 0
    dropped: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    abs_err: dict[str, list[float]] = field(default_factory=dict)
    last: dict = field(default_factory=dict)

    def frame(self, k: int) -> bytes:
        return self.feed.latest() if self.feed is not None else self.frames[(self.offset + k) % len(self.frames)]

    def truth_of(self, seq: int) -> dict[str, float]:
        return self.truth[(self.offset + seq) % len(self.truth)] if self.truth else {}


def contact_loop(n: int, phase: float) -> np.ndarray:
    """``(n, 6)`` poses (pose_z, pose_Rx, pose_Ry, shear_x, shear_y, shear_Rz): press, tilt and slide, looping."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False) + phase
    z = 0.5 + 5.0 * 0.5 * (1.0 - np.cos(t))  # 0.5 -> 5.5 mm and back
    rx = 20.0 * np.sin(2.0 * t)
    ry = 20.0 * np.cos(3.0 * t)
    sx = 4.0 * np.sin(t + 1.0)
    sy = 4.0 * np.sin(2.0 * t + 0.5)
    rz = 4.0 * np.sin(t)
    return np.stack([z, rx, ry, sx, sy, rz], 1)


def build_fingertips(sensors: list[str], frames_per_loop: int, sim_seed: int, n_hand: int) -> list[Fingertip]:
    from tactile.frames import encode_png
    from tactile.sim import contact_forces, hand_fingertips, render_frames

    by_id = {tip.id: tip for tip in hand_fingertips(n_hand, sim_seed)}
    out = []
    for k, sensor in enumerate(sensors):
        tip = by_id.get(sensor)
        if tip is None:
            raise typer.BadParameter(f"{sensor!r} is not a fingertip of the simulated hand (ids: {', '.join(by_id)})")
        poses = contact_loop(frames_per_loop, phase=k * 0.7)
        images = render_frames(tip, poses, rng=sim_seed * 1000 + k)
        forces = contact_forces(tip, poses)
        truth = [
            {"z": p[0], "Rx": p[1], "Ry": p[2], "Fx": f[0], "Fy": f[1], "Fz": f[2]}
            for p, f in zip(poses.tolist(), forces.tolist())
        ]
        out.append(Fingertip(sensor, [encode_png(im) for im in images], truth))
    return out


def _natural(name: str):
    return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", name)]


def read_frames_dir(folder: Path) -> tuple[list[bytes], list[dict[str, float]], str]:
    """Frames of ``folder`` in order, their ground truth, and what the folder was. A Bristol-layout folder
    (``targets*.csv`` + ``processed_images/`` or ``images/``) gives its CSV rows' frames and the contact targets its
    columns hold; any other folder its PNG/JPEG images in natural order (image_2 before image_10), without truth."""
    from tactile.dataset import DatasetError, find_image_dir, find_targets_csv
    from tactile.targets import CONTACT_TARGETS

    folder = Path(folder)
    if not folder.is_dir():
        raise typer.BadParameter(f"--frames {folder}: not a directory")
    try:
        csv_path, image_dir = find_targets_csv(folder), find_image_dir(folder)
    except DatasetError:
        csv_path = image_dir = None
    if csv_path is not None:
        with csv_path.open(newline="") as f:
            rows = list(csv.DictReader(f))[:MAX_FOLDER_FRAMES]
        columns = [(t.name, t.column) for t in CONTACT_TARGETS if rows and t.column in rows[0]]
        frames, truth = [], []
        for i, r in enumerate(rows):
            path = image_dir / (r.get("sensor_image") or "")
            if not path.is_file():
                raise typer.BadParameter(f"--frames {folder}: row {i + 1} names {path.name!r}, not in {image_dir}")
            try:
                truth.append({name: float(r[col]) for name, col in columns})
            except ValueError as e:
                raise typer.BadParameter(f"--frames {folder}: row {i + 1} of {csv_path.name}: {e}") from None
            frames.append(path.read_bytes())
        if not frames:
            raise typer.BadParameter(f"--frames {folder}: {csv_path.name} has no rows")
        return frames, truth, f"{folder} (Bristol layout, {len(frames)} frames, truth: {[n for n, _ in columns]})"
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=lambda p: _natural(p.name))
    if not files:
        raise typer.BadParameter(f"--frames {folder}: no targets*.csv + processed_images/ and no PNG/JPEG images")
    files = files[:MAX_FOLDER_FRAMES]
    return [p.read_bytes() for p in files], [], f"{folder} ({len(files)} images, no ground truth)"


def _one_per_sensor(option: str, values: list, sensors: list[str]) -> list:
    """One value shared by every sensor, or one per sensor in order."""
    if len(values) == 1:
        return values * len(sensors)
    if len(values) != len(sensors):
        raise typer.BadParameter(
            f"give {option} once (every sensor streams it) or once per sensor ({len(sensors)}: {', '.join(sensors)}), "
            f"not {len(values)} times"
        )
    return values


def folder_fingertips(sensors: list[str], folders: list[Path]) -> tuple[list[Fingertip], list[str]]:
    by_folder: dict[Path, tuple] = {}
    tips, described = [], []
    assigned = _one_per_sensor("--frames", folders, sensors)
    sharing = {f: [s for s, g in zip(sensors, assigned) if g == f] for f in assigned}
    for sensor, folder in zip(sensors, assigned):
        if folder not in by_folder:
            by_folder[folder] = read_frames_dir(folder)
            described.append(by_folder[folder][2])
        frames, truth, _ = by_folder[folder]
        k = sharing[folder].index(sensor)
        tips.append(Fingertip(sensor, frames, truth, offset=k * len(frames) // len(sharing[folder])))
    return tips, described


class CameraFeed:
    """OpenCV camera ``index`` read in a thread; ``latest()`` is the newest frame as PNG bytes."""

    def __init__(self, index: int):
        import cv2

        self.index = index
        self.cap = cv2.VideoCapture(index)
        ok, image = self.cap.read() if self.cap.isOpened() else (False, None)
        if not ok or image is None:
            self.cap.release()
            raise typer.BadParameter(f"--camera {index}: no camera opens at index {index} (cv2.VideoCapture)")
        self._frame = self._encode(image)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"camera-{index}", daemon=True)
        self._thread.start()

    @staticmethod
    def _encode(image) -> bytes:
        import cv2

        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise RuntimeError("cv2.imencode failed on a camera frame")
        return buf.tobytes()

    def _loop(self) -> None:
        while not self._stop.is_set():
            ok, image = self.cap.read()
            if not ok:
                time.sleep(0.01)  # a camera that stalls: keep sending its last frame
                continue
            self._frame = self._encode(image)

    def latest(self) -> bytes:
        return self._frame

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.cap.release()


def camera_fingertips(sensors: list[str], cameras: list[int]) -> tuple[list[Fingertip], list[CameraFeed]]:
    feeds: dict[int, CameraFeed] = {}
    tips = []
    try:
        for sensor, index in zip(sensors, _one_per_sensor("--camera", cameras, sensors)):
            if index not in feeds:
                feeds[index] = CameraFeed(index)
            tips.append(Fingertip(sensor, [], [], feed=feeds[index]))
    except BaseException:
        for f in feeds.values():
            f.close()
        raise
    return tips, list(feeds.values())


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def summary(tips: list[Fingertip], seconds: float) -> dict:
    rows = []
    for t in tips:
        rows.append(
            {
                "sensor": t.sensor,
                "sent": t.sent,
                "answered": t.answered,
                "dropped": t.dropped,
                "errors": t.errors,
                "lost": t.sent - t.answered - t.dropped - t.errors,
                "p50_ms": _percentile(t.latencies_ms, 50),
                "p99_ms": _percentile(t.latencies_ms, 99),
                "mae": {k: float(np.mean(v)) for k, v in t.abs_err.items() if v},
            }
        )
    all_lat = [x for t in tips for x in t.latencies_ms]
    total = {
        "seconds": seconds,
        "sent": sum(r["sent"] for r in rows),
        "answered": sum(r["answered"] for r in rows),
        "dropped": sum(r["dropped"] for r in rows),
        "errors": sum(r["errors"] for r in rows),
        "lost": sum(r["lost"] for r in rows),
        "p50_ms": _percentile(all_lat, 50),
        "p99_ms": _percentile(all_lat, 99),
        "answered_per_s": sum(r["answered"] for r in rows) / seconds if seconds else 0.0,
    }
    return {"fingertips": rows, "total": total}


def render_table(tips: list[Fingertip], elapsed: float):
    from rich.table import Table

    table = Table(title=f"tactile-rig  {elapsed:5.1f} s", expand=False)
    for col in ("sensor", "sent", "answered", "dropped", "p50 ms", "p99 ms"):
        table.add_column(col, justify="right")
    for name in SHOWN_TARGETS:
        table.add_column(f"{name} pred/true", justify="right")
    for t in tips:
        cells = [
            t.sensor,
            str(t.sent),
            str(t.answered),
            str(t.dropped),
            f"{_percentile(t.latencies_ms[-500:], 50):.1f}",
            f"{_percentile(t.latencies_ms[-500:], 99):.1f}",
        ]
        for name in SHOWN_TARGETS:
            if name in t.last.get("pred", {}):
                true = t.last["true"].get(name)
                cells.append(f"{t.last['pred'][name]:6.2f} / " + (f"{true:6.2f}" if true is not None else "     -"))
            else:
                cells.append("-")
        table.add_row(*cells)
    return table


def _record_answer(tip: Fingertip, answer: StreamAnswer) -> None:
    if not answer.ok:
        tip.errors += 1
        return
    tip.answered += 1
    if answer.rtt_ms is not None:
        tip.latencies_ms.append(answer.rtt_ms)
    truth = tip.truth_of(answer.seq) if answer.seq is not None else {}
    pred = {k: float(v) for k, v in answer.targets.items()}
    for k, v in truth.items():
        if k in pred:
            tip.abs_err.setdefault(k, []).append(abs(pred[k] - v))
    tip.last = {"pred": pred, "true": truth}


async def _sender(stream, tip: Fingertip, rate: float, t0: float, seconds: float, hand: bool) -> None:
    period = 1.0 / rate
    # Frames k with k / rate < seconds, counted, not timed: (t0 + k / rate) - t0 rounds, and sent one extra now and then.
    n = math.ceil(seconds * rate - 1e-9)
    k = 0
    while k < n:
        due = t0 + k * period
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        frame = tip.frame(k)
        await (stream.send(tip.sensor, frame) if hand else stream.send(frame))
        tip.sent += 1
        k += 1


async def _receiver(stream, tips: dict[str, Fingertip], done: asyncio.Event) -> None:
    while not (done.is_set() and stream.pending() == 0):
        answer = await stream.recv(timeout=0.25)
        if answer is not None and answer.sensor in tips:
            _record_answer(tips[answer.sensor], answer)


async def stream(
    url: str,
    tips: list[Fingertip],
    rate: float,
    seconds: float,
    mode: str,
    live: bool,
    drain_s: float = 5.0,
    api_key: str | None = None,
) -> dict:
    """Stream ``tips`` at ``rate`` frames/s each for ``seconds`` over one hand socket (``mode`` "hand") or one
    socket per fingertip ("sockets"); wait up to ``drain_s`` for the last answers; the summary."""
    async with AsyncTactileClient(url, api_key=api_key) as tc, AsyncExitStack() as stack:
        if mode == "hand":
            groups = [(await stack.enter_async_context(tc.hand([t.sensor for t in tips])), tips)]
        else:
            groups = [(await stack.enter_async_context(tc.stream(t.sensor)), [t]) for t in tips]
        done = asyncio.Event()
        t0 = time.perf_counter() + 0.05
        senders = [
            asyncio.create_task(_sender(s, t, rate, t0, seconds, mode == "hand")) for s, group in groups for t in group
        ]
        receivers = [asyncio.create_task(_receiver(s, {t.sensor: t for t in group}, done)) for s, group in groups]

        async def show():
            from rich.live import Live

            with Live(render_table(tips, 0.0), refresh_per_second=4) as view:
                while not done.is_set() or not all(r.done() for r in receivers):
                    view.update(render_table(tips, time.perf_counter() - t0))
                    await asyncio.sleep(0.25)
                view.update(render_table(tips, time.perf_counter() - t0))

        display = asyncio.create_task(show()) if live else None
        try:
            await asyncio.gather(*senders)
            sent_done = time.perf_counter()
            done.set()
            try:
                await asyncio.wait_for(asyncio.gather(*receivers), timeout=drain_s)
            except asyncio.TimeoutError:
                pass
        finally:
            done.set()
            for task in (*senders, *receivers):
                task.cancel()
            await asyncio.gather(*senders, *receivers, return_exceptions=True)
            if display:
                await asyncio.gather(display, return_exceptions=True)
        for s, group in groups:
            counts = s.counts
            for t in group:
                t.dropped = counts[t.sensor].dropped
        result = summary(tips, sent_done - t0)
        result["total"]["reconnects"] = sum(s.reconnects for s, _ in groups)
        return result


def _default_sensors(url: str, api_key: str | None = None) -> list[str]:
    with TactileClient(url, api_key=api_key, timeout=10) as tc:  # follows the pages of GET /v1/sensors
        return sorted(str(s["id"]) for s in tc.sensors() if str(s["id"]).startswith("sim_tip_"))


@app.command()
def main(
    url: Annotated[str, typer.Option(help="Base URL of a running tactile-serve.")] = "http://127.0.0.1:8000",
    sensors: Annotated[
        str, typer.Option(help="Comma-separated fingertip ids (default: the server's sim_tip_* sensors).")
    ] = "",
    rate: Annotated[float, typer.Option(min=0.1, max=2000, help="Frames per second per fingertip.")] = 60.0,
    seconds: Annotated[float, typer.Option(min=0.1, max=24 * 3600, help="How long to stream.")] = 10.0,
    mode: Annotated[
        str, typer.Option(help="'hand': one multiplexed socket; 'sockets': one socket per fingertip.")
    ] = "hand",
    sim_seed: Annotated[
        int, typer.Option(help="Seed of the simulated hand (the default model's training data used 0).")
    ] = 0,
    hand_size: Annotated[int, typer.Option(min=1, help="Fingertips in the simulated hand the ids are drawn from.")] = 5,
    frames_per_loop: Annotated[
        int, typer.Option(min=4, max=10000, help="Distinct frames in each fingertip's contact loop.")
    ] = 120,
    live: Annotated[bool, typer.Option("--live/--no-live", help="Show the live table.")] = True,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the summary as JSON to this file.")] = None,
    frames_dirs: Annotated[
        list[Path] | None,
        typer.Option(
            "--frames",
            help="Stream real frames from DIR instead of the simulated hand, cycling through them: a Bristol-layout "
            "folder (targets_images.csv + processed_images/; its pose/force columns are the ground truth) or any "
            "folder of PNG/JPEG images (natural order, no ground truth). Once: every sensor streams DIR (each from "
            "its own starting frame); or once per sensor, in --sensors order. At most 10000 frames per folder.",
            metavar="DIR",
        ),
    ] = None,
    camera: Annotated[
        list[int] | None,
        typer.Option(
            "--camera",
            help="Stream the live frames of OpenCV camera N (cv2.VideoCapture(N), sent as PNG, the newest at each "
            "tick). Once: every sensor streams it; or once per sensor, in --sensors order.",
            metavar="N",
        ),
    ] = None,
) -> None:
    """Stream fingertips (simulated, a folder of frames, or a camera) to a running server; show predictions
    against ground truth where there is one, with latency percentiles."""
    if mode not in ("hand", "sockets"):
        raise typer.BadParameter("--mode must be 'hand' or 'sockets'")
    if frames_dirs and camera:
        raise typer.BadParameter("give --frames or --camera, not both")
    try:
        ids = [s for s in sensors.split(",") if s] or _default_sensors(url)
    except Exception as e:  # the server is not there or not ready: say so plainly
        typer.echo(f"error: cannot list sensors at {url}: {e}", err=True)
        raise typer.Exit(2) from None
    if not ids:
        typer.echo("error: the server has no sim_tip_* sensors; pass --sensors", err=True)
        raise typer.Exit(2)
    feeds: list[CameraFeed] = []
    if frames_dirs:
        tips, described = folder_fingertips(ids, frames_dirs)
        for d in described:
            typer.echo(f"frames: {d}")
    elif camera:
        tips, feeds = camera_fingertips(ids, camera)
        typer.echo(f"cameras: {', '.join(str(f.index) for f in feeds)} -> {', '.join(ids)}")
    else:
        typer.echo(f"rendering {frames_per_loop} frames for each of {', '.join(ids)} ...")
        tips = build_fingertips(ids, frames_per_loop, sim_seed, max(hand_size, len(ids)))
    try:
        result = asyncio.run(stream(url, tips, rate, seconds, mode, live))
    except (OSError, TactileError) as e:
        typer.echo(f"error: cannot stream to {url}: {e}", err=True)
        raise typer.Exit(2) from None
    finally:
        for f in feeds:
            f.close()
    tot = result["total"]
    typer.echo(
        f"sent {tot['sent']}  answered {tot['answered']}  dropped {tot['dropped']}  errors {tot['errors']}  "
        f"lost {tot['lost']}  |  {tot['answered_per_s']:.1f} answers/s  p50 {tot['p50_ms']:.1f} ms  p99 {tot['p99_ms']:.1f} ms"
    )
    for row in result["fingertips"]:
        mae = "  ".join(f"{k} {v:.3g}" for k, v in row["mae"].items())
        typer.echo(f"  {row['sensor']}: MAE {mae or '- (no ground truth)'}")
    if json_out:
        json_out.write_text(json.dumps(result, indent=2))
    if tot["lost"]:
        raise typer.Exit(1)


if __name__ == "__main__":
    app()
