"""``tactile-experiments``: run the paper's protocols, rebuild tables and figures, list the planned runs."""

from __future__ import annotations

from pathlib import Path

import typer

from training.experiments.profiles import PROFILES, get_profile

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="The paper's protocols (Tr1-Te1, Tr5-Te1, Tr4-TeU, real cross-sensor) with tables, figures and a report.",
)

_PROFILE_HELP = "; ".join(f"{p.name}: {p.description}" for p in PROFILES.values())


def _profile(name: str):
    try:
        return get_profile(name)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--profile") from None


@app.command()
def run(
    profile: str = typer.Option("smoke", "--profile", help=_PROFILE_HELP),
    out: Path = typer.Option(..., "--out", help="study folder (data, runs, tables, figures, report.md)"),
    force: bool = typer.Option(
        False, "--force", help="re-run finished runs (and the pretraining) instead of skipping them"
    ),
    only: str | None = typer.Option(
        None, "--only", help="run ids matching these comma-separated patterns, e.g. 'sim/Tr4-TeU/*'"
    ),
    real_data: Path | None = typer.Option(
        None,
        "--real-data",
        help="folder with the real sensor folders (default $TACTILE_REAL_DATA or ../shared/data/tactip_real)",
    ),
    pretrained: Path | None = typer.Option(None, "--pretrained", help="local ImageNet ViT snapshot (paper profile)"),
    publish_best: str | None = typer.Option(
        None, "--publish-best", help="publish each family's best run as NAME-<family>"
    ),
    publish_from: str = typer.Option("sim/Tr5-Te1/*", "--publish-from", help="which runs --publish-best chooses among"),
    store: Path | None = typer.Option(
        None, "--store", help="model store folder for --publish-best", envvar="TACTILE_STORE"
    ),
    threads: int | None = typer.Option(
        None,
        "--threads",
        min=1,
        help="torch CPU threads (default: all cores). On a "
        "shared machine 1 is much faster: OpenMP threads spin-wait at barriers when "
        "other jobs hold the cores",
    ),
    train_seed: int | None = typer.Option(
        None,
        "--train-seed",
        help="training seed (initialisation, batch order, augmentation); the data and splits keep the profile "
        "seed. Default: the profile seed. Another value in another --out measures run-to-run spread.",
    ),
) -> None:
    """Run (or resume) a study and write its tables, figures and report."""
    from training.experiments.runner import StudyError, StudyOptions, default_real_root, run_study

    prof = _profile(profile)
    if pretrained is not None and not pretrained.is_dir():
        raise typer.BadParameter(
            f"{pretrained}: not a folder (expected a local ViT snapshot)", param_hint="--pretrained"
        )
    opts = StudyOptions(
        out=out,
        train_seed=train_seed,
        force=force,
        only=only,
        real_root=real_data or default_real_root(),
        pretrained=pretrained,
        publish_best=publish_best,
        publish_from=publish_from,
        store=store,
        threads=threads,
    )
    try:
        run_study(prof, opts)
    except StudyError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None


@app.command()
def report(
    profile: str = typer.Option("smoke", "--profile"),
    out: Path = typer.Option(..., "--out", help="an existing study folder"),
    real_data: Path | None = typer.Option(None, "--real-data"),
    before: Path | None = typer.Option(
        None,
        "--before",
        help="an earlier study folder: report.md then sets its mean MAEs beside this study's (before / after)",
    ),
) -> None:
    """Rebuild tables, figures and report.md from the finished runs, training nothing."""
    from training.experiments.protocols import plan_units, read_metrics
    from training.experiments.runner import PRETRAIN_DIR, _console, default_real_root, finish_outputs
    from training.pretrain import load_meta

    prof = _profile(profile)
    metrics = read_metrics(out)
    if not metrics:
        raise typer.BadParameter(f"{out}: no finished runs (runs/**/metrics.json)", param_hint="--out")
    if before is not None and not (before / "tables.json").is_file():
        raise typer.BadParameter(f"{before}: no tables.json (not a study folder)", param_hint="--before")
    sim = sorted({s for m in metrics if m["domain"] == "sim" for s in m["train_sensors"]})
    real_root = real_data or default_real_root()
    real = [s for s in prof.real.sensors if (real_root / s).is_dir() or any(s in m["train_sensors"] for m in metrics)]
    units = plan_units(prof, sim, real)
    # The setup facts (device, wall time, runs trained) belong to the `run` that trained the runs: keep what its
    # study.json recorded rather than the zeros of an invocation that trained nothing.
    run_info = {**(_last_run_info(out) or {}), "real_sensors": real, "rerendered": True}
    finish_outputs(prof, units, out, metrics, load_meta(out / PRETRAIN_DIR) or None, run_info, before)
    _console().print(f"wrote {out / 'report.md'}")


def _last_run_info(out: Path) -> dict | None:
    import json

    try:
        info = json.loads((Path(out) / "study.json").read_text()).get("run_info")
    except (OSError, ValueError, AttributeError):
        return None
    # A report-only invocation of an older version recorded zeros here; those are no facts about the run.
    if not isinstance(info, dict) or info.get("device") == "n/a (report only)":
        return None
    return {k: v for k, v in info.items() if k != "rerendered"}


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True}, add_help_option=False)
def newsensor(ctx: typer.Context) -> None:
    """The new-sensor story: parents that never saw a fingertip, zero-shot, then calibrated on N of its labelled
    frames (the service's calibration code), scored on the rest: --parent CKPT [CKPT ...] --data DIR
    [--frames 0 25 50 100 400] [--seeds 0 1 2] [--test N] [--threads 1] [--out results/calibration]
    (or --from-json F ... to redraw); --help lists every option."""
    from training.experiments.newsensor import main as curve

    raise typer.Exit(curve(list(ctx.args)))


@app.command("list")
def list_runs(
    profile: str = typer.Option("smoke", "--profile"),
    out: Path | None = typer.Option(None, "--out", help="a study folder, to mark finished runs"),
    sim_sensors: int = typer.Option(None, help="override the number of simulated fingertips"),
) -> None:
    """List a profile's planned runs (and which are finished in --out)."""
    from rich.table import Table

    from training.experiments.protocols import plan_units
    from training.experiments.runner import _console

    prof = _profile(profile)
    n = sim_sensors or prof.sim.sensors
    units = plan_units(prof, [f"sim_tip_{i}" for i in range(n)], list(prof.real.sensors))
    t = Table(title=f"profile {prof.name}: {len(units)} runs")
    for c in ("run id", "trains on", "evaluations", "done"):
        t.add_column(c)
    for u in units:
        t.add_row(
            u.id,
            ", ".join(u.train_sensors),
            ", ".join(f"{e.protocol}:{e.test_sensor}" for e in u.evaluations),
            "yes" if out and u.done(out) else "",
        )
    _console().print(t)


if __name__ == "__main__":
    app()
