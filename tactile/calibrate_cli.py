"""``tactile-calibrate``: calibrate a registered fingertip from a Bristol-layout folder of labelled frames.

    tactile-calibrate --sensor ID --data DIR [--frames N] [--seed S] (--server URL [--api-key K] | --store DIR)

With ``--store`` it runs here, against the store directly, through the same code as the service's worker
(``tactile.calibration.calibrate_sensor``). With ``--server`` it uploads the CSV and frames to
``POST /v1/sensors/{id}/calibrations`` and follows the job until it ends. ``--frames N`` sends N rows: the first N,
or a seeded random N with ``--seed``. Exit code 0 when the sensor was re-bound, 1 when the calibration did not help
or failed, 2 for bad arguments or input.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split("\n\n")[0])


def _print_result(rec: dict) -> None:
    m = rec.get("metrics") or {}
    order = ("z", "Rx", "Ry", "Fx", "Fy", "Fz")  # the service's JSON comes with sorted keys
    before = {t: m["before"][t] for t in order if t in (m.get("before") or {})}
    after = m.get("after") or {}
    if before:
        typer.echo("held-back MAE      " + "  ".join(f"{t:>8}" for t in before))
        typer.echo("  before           " + "  ".join(f"{before[t]:8.3f}" for t in before))
        typer.echo("  after            " + "  ".join(f"{after.get(t, float('nan')):8.3f}" for t in before))
        typer.echo(
            f"  score (mean normalised MAE) {m.get('score_before'):.4f} -> {m.get('score_after'):.4f}; "
            f"method {m.get('method')}; {m.get('fit_frames')} fitting / {m.get('heldout_frames')} held-back frames"
        )
    if rec.get("status") == "succeeded":
        typer.echo(f"succeeded: sensor {rec.get('sensor')} now uses {rec.get('model')}")
    else:
        typer.echo(f"{rec.get('status')}: {rec.get('error')}", err=True)


@app.command()
def main(
    sensor: Annotated[str, typer.Option(help="the registered sensor id")],
    data: Annotated[Path, typer.Option(help="Bristol-layout folder: targets_images.csv + processed_images/")],
    frames: Annotated[int | None, typer.Option(help="use N rows (default: all)")] = None,
    seed: Annotated[
        int | None, typer.Option(help="pick the N rows at random with this seed (default: the first N)")
    ] = None,
    server: Annotated[str | None, typer.Option(help="the service's URL, e.g. http://localhost:8000")] = None,
    api_key: Annotated[str | None, typer.Option(help="API key (default: $TACTILE_API_KEY)")] = None,
    store: Annotated[Path | None, typer.Option(help="run locally against this store")] = None,
    time_budget: Annotated[float, typer.Option(help="seconds the fitting may take (--store)")] = 300.0,
    threads: Annotated[
        int, typer.Option(help="torch threads for the fitting (--store); 1 is fastest on a busy box")
    ] = 1,
    as_json: Annotated[bool, typer.Option("--json", help="print the final job record as JSON")] = False,
) -> None:
    from tactile.calibration import CalibrationError, read_bristol_dir

    if (server is None) == (store is None):
        typer.echo("error: give exactly one of --server URL or --store DIR", err=True)
        raise typer.Exit(2)
    if frames is not None and frames < 1:
        typer.echo("error: --frames must be at least 1", err=True)
        raise typer.Exit(2)
    try:
        csv_bytes, files = read_bristol_dir(data, frames, seed)
    except (CalibrationError, OSError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    if store is not None:
        import torch

        torch.set_num_threads(max(1, threads))
    rec = (_remote if server else _local)(sensor, csv_bytes, files, server or store, api_key, seed, time_budget)
    if as_json:
        typer.echo(json.dumps(rec, indent=2))
    else:
        _print_result(rec)
    raise typer.Exit(0 if rec.get("status") == "succeeded" else 1)


def _bar():
    from tqdm import tqdm

    return tqdm(
        total=100,
        desc="calibrating",
        unit="%",
        bar_format="{l_bar}{bar}| {n:.0f}% [{elapsed}<{postfix}]",
        file=sys.stderr,
    )


def _local(sensor, csv_bytes, files, store_dir, api_key, seed, budget) -> dict:
    from model_store import ModelStore, StoreError
    from tactile.calibration import CalibrationError, CalibrationOptions, calibrate_sensor

    try:
        store = ModelStore(store_dir, create=False)
        bar = _bar()

        def report(progress, eta, stage):
            bar.n = round(100 * progress)
            bar.set_postfix_str(f"eta {eta:.0f} s, {stage}" if eta is not None else stage, refresh=True)

        out = calibrate_sensor(
            store, sensor, csv_bytes, files, CalibrationOptions(seed=seed or 0, time_budget_s=budget), report=report
        )
        bar.close()
    except (CalibrationError, StoreError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    except TimeoutError as e:
        out = {"status": "failed", "error": str(e), "metrics": None, "model": None}
    return {"sensor": sensor, **out}


def _remote(sensor, csv_bytes, files, server, api_key, seed, budget) -> dict:
    import httpx

    key = api_key or os.environ.get("TACTILE_API_KEY")
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    base = server.rstrip("/")
    parts = [("targets", ("targets.csv", csv_bytes, "text/csv"))]
    parts += [("frames", (name, data, "image/png")) for name, data in files.items()]
    with httpx.Client(timeout=120) as client:
        r = client.post(
            f"{base}/v1/sensors/{sensor}/calibrations", headers=headers, files=parts, data={"seed": str(seed or 0)}
        )
        if r.status_code != 202:
            try:
                msg = r.json().get("error", r.text)
            except ValueError:
                msg = r.text
            typer.echo(f"error: {r.status_code} {msg}", err=True)
            raise typer.Exit(2)
        job = r.json()
        url = base + r.headers.get("location", f"/v1/calibrations/{job['id']}")
        typer.echo(f"job {job['id']} queued", err=True)
        bar = _bar()
        try:
            while job["status"] in ("queued", "running"):
                time.sleep(1.0)
                job = client.get(url).json()
                bar.n = round(100 * (job.get("progress") or 0))
                eta = job.get("eta_s")
                bar.set_postfix_str(
                    f"{job['status']}, eta {eta:.0f} s" if eta is not None else job["status"], refresh=True
                )
        except KeyboardInterrupt:
            client.delete(url, headers=headers)
            typer.echo("\ncancelled", err=True)
            raise typer.Exit(1) from None
        finally:
            bar.close()
    return job


if __name__ == "__main__":
    app()
