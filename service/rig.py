"""``tactile-rig``: a simulated five-fingertip hand streaming to a running ``tactile-serve``.

Each fingertip of the simulated hand (``tactile.sim.hand_fingertips``, the same seed as the default model's
training data, so ids and fingertips match ``sim_tip_0`` ...) presses, tilts and slides on a smooth loop of
contact states. Frames are rendered and PNG-encoded before streaming starts (rendering live would compete
with the server for the same cores), then sent at a fixed rate per fingertip over WebSocket: one hand socket
with the documented framing (``--mode hand``) or one socket per fingertip (``--mode sockets``). A live table
shows each fingertip's predictions against ground truth and end-to-end latency percentiles; the summary
(also ``--json FILE``) gives sent / answered / dropped / lost counts.

Latency is end to end on the client: from just before a frame is sent to the arrival of its answer.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from tactile_client.framing import pack

app = typer.Typer(add_completion=False, help=__doc__.split("\n\n")[0])

SHOWN_TARGETS = ("z", "Rx", "Ry", "Fz")


@dataclass
class Fingertip:
    """One streamed fingertip: pre-encoded frames of its contact loop and their ground truth."""

    sensor: str
    frames: list[bytes]
    truth: list[dict[str, float]]
    sent: int = 0
    send_times: dict[int, float] = field(default_factory=dict)
    answered: int = 0
    errors: int = 0
    dropped: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    abs_err: dict[str, list[float]] = field(default_factory=dict)
    last: dict = field(default_factory=dict)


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
                cells.append(f"{t.last['pred'][name]:6.2f} / {t.last['true'][name]:6.2f}")
            else:
                cells.append("-")
        table.add_row(*cells)
    return table


def _record_answer(tip: Fingertip, msg: dict, now: float) -> None:
    if "seq" not in msg:
        tip.errors += 1
        return
    seq = int(msg["seq"])
    sent_at = tip.send_times.pop(seq, None)
    # Frames the server dropped never get an answer: forget their send times.
    for old in [s for s in tip.send_times if s < seq]:
        del tip.send_times[old]
    if "error" in msg:
        tip.errors += 1
        return
    tip.answered += 1
    tip.dropped = int(msg.get("dropped", tip.dropped))
    if sent_at is not None:
        tip.latencies_ms.append((now - sent_at) * 1000.0)
    truth = tip.truth[seq % len(tip.truth)]
    pred = {k: float(msg[k]) for k in truth if k in msg}
    for k, v in pred.items():
        tip.abs_err.setdefault(k, []).append(abs(v - truth[k]))
    tip.last = {"pred": pred, "true": truth}


def _hand_message(sensor: str, frame: bytes) -> bytes:
    return pack(sensor, frame)  # the one hand framing (tactile_client.framing), as the server reads it


async def _sender(ws, tip: Fingertip, rate: float, t0: float, seconds: float, hand: bool) -> None:
    period = 1.0 / rate
    k = 0
    while True:
        due = t0 + k * period
        if due - t0 >= seconds:
            return
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        frame = tip.frames[k % len(tip.frames)]
        tip.send_times[k] = time.perf_counter()
        await ws.send(_hand_message(tip.sensor, frame) if hand else frame)
        tip.sent += 1
        k += 1


async def _receiver(ws, tips: dict[str, Fingertip], done: asyncio.Event) -> None:
    async for raw in ws:
        now = time.perf_counter()
        msg = json.loads(raw)
        tip = tips.get(msg.get("sensor"))
        if tip is None:
            continue
        _record_answer(tip, msg, now)
        if done.is_set() and all(t.answered + t.dropped + t.errors >= t.sent for t in tips.values()):
            return


async def stream(
    url: str, tips: list[Fingertip], rate: float, seconds: float, mode: str, live: bool, drain_s: float = 5.0
) -> dict:
    import websockets

    base = url.rstrip("/").replace("http://", "ws://").replace("https://", "wss://")
    max_size = 16 * 1024 * 1024
    if mode == "hand":
        sockets = [(await websockets.connect(f"{base}/v1/stream", max_size=max_size), tips)]
    else:
        sockets = [
            (await websockets.connect(f"{base}/v1/stream?sensor={t.sensor}", max_size=max_size), [t]) for t in tips
        ]
    done = asyncio.Event()
    t0 = time.perf_counter() + 0.05
    senders = [
        asyncio.create_task(_sender(ws, t, rate, t0, seconds, mode == "hand")) for ws, group in sockets for t in group
    ]
    receivers = [asyncio.create_task(_receiver(ws, {t.sensor: t for t in group}, done)) for ws, group in sockets]

    async def show():
        from rich.live import Live

        with Live(render_table(tips, 0.0), refresh_per_second=4) as view:
            while not done.is_set() or not all(r.done() for r in receivers):
                view.update(render_table(tips, time.perf_counter() - t0))
                await asyncio.sleep(0.25)
            view.update(render_table(tips, time.perf_counter() - t0))

    display = asyncio.create_task(show()) if live else None
    await asyncio.gather(*senders)
    sent_done = time.perf_counter()
    done.set()
    # Wake receivers that already hold every answer.
    try:
        await asyncio.wait_for(asyncio.gather(*receivers), timeout=drain_s)
    except asyncio.TimeoutError:
        pass
    for ws, _ in sockets:
        await ws.close()
    for r in receivers:
        r.cancel()
    if display:
        await asyncio.gather(display, return_exceptions=True)
    return summary(tips, sent_done - t0)


def _default_sensors(url: str) -> list[str]:
    import httpx

    ids: list[str] = []
    offset: str | None = "0"
    while offset is not None:  # GET /v1/sensors is paged (X-Next-Offset while more follow)
        r = httpx.get(url.rstrip("/") + "/v1/sensors", params={"limit": 1000, "offset": offset}, timeout=10)
        r.raise_for_status()
        ids += [s["id"] for s in r.json()]
        offset = r.headers.get("x-next-offset")
    return sorted(i for i in ids if str(i).startswith("sim_tip_"))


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
) -> None:
    """Stream simulated fingertips to a running server and show predictions against ground truth."""
    if mode not in ("hand", "sockets"):
        raise typer.BadParameter("--mode must be 'hand' or 'sockets'")
    try:
        ids = [s for s in sensors.split(",") if s] or _default_sensors(url)
    except Exception as e:  # the server is not there or not ready: say so plainly
        typer.echo(f"error: cannot list sensors at {url}: {e}", err=True)
        raise typer.Exit(2) from None
    if not ids:
        typer.echo("error: the server has no sim_tip_* sensors; pass --sensors", err=True)
        raise typer.Exit(2)
    typer.echo(f"rendering {frames_per_loop} frames for each of {', '.join(ids)} ...")
    tips = build_fingertips(ids, frames_per_loop, sim_seed, max(hand_size, len(ids)))
    try:
        result = asyncio.run(stream(url, tips, rate, seconds, mode, live))
    except OSError as e:
        typer.echo(f"error: cannot stream to {url}: {e}", err=True)
        raise typer.Exit(2) from None
    tot = result["total"]
    typer.echo(
        f"sent {tot['sent']}  answered {tot['answered']}  dropped {tot['dropped']}  errors {tot['errors']}  "
        f"lost {tot['lost']}  |  {tot['answered_per_s']:.1f} answers/s  p50 {tot['p50_ms']:.1f} ms  p99 {tot['p99_ms']:.1f} ms"
    )
    for row in result["fingertips"]:
        mae = "  ".join(f"{k} {v:.3g}" for k, v in row["mae"].items())
        typer.echo(f"  {row['sensor']}: MAE {mae}")
    if json_out:
        json_out.write_text(json.dumps(result, indent=2))
    if tot["lost"]:
        raise typer.Exit(1)


if __name__ == "__main__":
    app()
