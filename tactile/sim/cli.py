"""``tactile-sim``: simulated TacTip fingertips as labelled sensor folders."""

from __future__ import annotations

import time


def _process_start() -> float:
    """perf_counter() value at which this process started (interpreter start-up included), on Linux."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        import os

        return time.perf_counter() - (uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.perf_counter()


_T_START = _process_start()  # the printed rate includes start-up

from pathlib import Path  # noqa: E402

import typer  # noqa: E402

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Simulated five-fingertip TacTip hand.")


@app.callback()
def main() -> None:
    """Simulated TacTip fingertips: labelled frames with forces, in the Bristol layout."""


@app.command()
def generate(
    out: Path = typer.Option(..., "--out", help="Folder that receives one sub-folder per fingertip."),
    sensors: int = typer.Option(5, "--sensors", min=1, help="Number of fingertips (sim_tip_0 ...)."),
    per_sensor: int = typer.Option(400, "--per-sensor", min=1, help="Labelled frames per fingertip."),
    seed: int = typer.Option(0, "--seed", help="Same seed, same bytes."),
    spread: float = typer.Option(
        1.0,
        "--spread",
        min=0.0,
        max=3.0,
        help="Variation between fingertips: 1 = like real TacTips, more for pretraining.",
    ),
    workers: int = typer.Option(
        0, "--workers", min=0, help="Worker processes (0 = one per CPU). Output does not depend on it."
    ),
    prefix: str = typer.Option("sim_tip", "--prefix", help="Sensor id prefix."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace fingertip folders that already exist."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Write DIR/<sensor_id>/ folders: targets_images.csv, processed_images/, JSON sidecars, sensor.json."""
    from tactile.sim.generate import generate as run
    from tactile.sim.model import SimError

    try:
        result = run(
            out,
            sensors,
            per_sensor,
            seed,
            spread=spread,
            workers=workers or None,
            overwrite=overwrite,
            progress=progress,
            prefix=prefix,
        )
    except SimError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    except OSError as e:  # unwritable or full output folder
        typer.echo(f"error: cannot write under {out}: {e}", err=True)
        raise typer.Exit(2) from None
    elapsed = time.perf_counter() - _T_START
    typer.echo(f"wrote {len(result.folders)} fingertips x {per_sensor} frames = {result.frames} frames to {out}")
    typer.echo(
        f"rate: {result.frames / elapsed:.0f} frames/s including start-up ({elapsed:.2f} s wall); "
        f"{result.rate:.0f} frames/s generating ({result.seconds:.2f} s); "
        f"CPU {result.cpu_ms_per_frame:.2f} ms/frame over all processes"
    )


if __name__ == "__main__":
    app()
