"""``tactile-store``: inspect and manage the model store from the shell.

Every command takes ``--store DIR`` (default ``$TACTILE_STORE``) and ``--json`` (one JSON document on stdout, for
scripts). Errors are one line on stderr (and ``{"error": ...}`` on stdout with ``--json``) with exit status 1;
``verify`` exits 1 if anything fails and names each failure.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from model_store.errors import NotFoundError, StoreError
from model_store.store import (
    ENV_ROOT,
    MANIFEST_FILE,
    MAX_JSON_BYTES,
    WEIGHTS_FILE,
    ModelStore,
    SensorRecord,
    VersionInfo,
    default_root,
    parse_ref,
)

app = typer.Typer(
    name="tactile-store",
    help="Inspect and manage the tactile model store (versions, aliases, sensors, integrity).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

out = Console(highlight=False)
err = Console(stderr=True, highlight=False)

StoreOpt = Annotated[
    Path | None,
    typer.Option(
        "--store",
        envvar=ENV_ROOT,
        help=f"store directory (default: ${ENV_ROOT}, else ~/.local/share/tactile/store)",
        show_default=False,
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON document for scripts")]


class _Fail(Exception):
    pass


@contextlib.contextmanager
def _errors(as_json: bool) -> Iterator[None]:
    """Turn every expected failure into a one-line message and exit status 1, never a traceback."""
    try:
        yield
    except (StoreError, OSError, _Fail) as exc:
        msg = str(exc) if not isinstance(exc, OSError) else f"{exc.strerror or exc}: {exc.filename or ''}".strip()
        if as_json:
            print(json.dumps({"error": msg}))
        err.print(f"[bold red]error:[/] {msg}", markup=True, soft_wrap=True)
        raise typer.Exit(1) from None


def _open(store: Path | None, create: bool = False) -> ModelStore:
    return ModelStore(store if store is not None else default_root(), create=create)


def _emit(data: Any) -> None:
    print(json.dumps(data, indent=2, default=str))


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (dict, list)):
        return json.dumps(value, separators=(",", ":"), default=str)
    return "" if value is None else str(value)


def _flat_metrics(metrics: Any, limit: int | None = None) -> list[tuple[str, Any]]:
    """Flatten ``checkpoint.metrics`` (any nesting) to (dotted key, scalar) pairs."""
    items: list[tuple[str, Any]] = []

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, sub in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), sub)
        elif isinstance(v, (int, float, str, bool)) or v is None:
            items.append((prefix, v))

    walk("", metrics if isinstance(metrics, dict) else {})
    return items[:limit] if limit else items


def _version_row(info: VersionInfo) -> dict[str, Any]:
    ckpt = info.checkpoint
    return {
        "name": info.name,
        "version": info.version,
        "created": info.created,
        "parent": info.parent,
        "aliases": info.aliases,
        "arch": ckpt.get("arch"),
        "metrics": ckpt.get("metrics") or {},
    }


# --------------------------------------------------------------------------------------------- commands


@app.command("list")
def list_cmd(store: StoreOpt = None, as_json: JsonOpt = False) -> None:
    """Models with their versions, aliases, creation times and key metrics."""
    with _errors(as_json):
        s = _open(store)
        models = []
        for name in s.list_models():
            try:
                models.append(
                    {"name": name, "aliases": s.aliases(name), "versions": [_version_row(v) for v in s.versions(name)]}
                )
            except NotFoundError:
                continue  # its last version was removed while listing
        if as_json:
            _emit(models)
            return
        if not models:
            out.print(f"no models in {s.root}")
            return
        t = Table(title=f"models in {s.root}")
        for col in ("model", "version", "aliases", "arch"):
            t.add_column(col)
        t.add_column("created", no_wrap=True)
        t.add_column("parent")
        t.add_column("metrics", overflow="fold")
        for m in models:
            for row in m["versions"]:
                metrics = ", ".join(f"{k}={_fmt(v)}" for k, v in _flat_metrics(row["metrics"], 4))
                t.add_row(
                    m["name"],
                    row["version"],
                    ", ".join(row["aliases"]),
                    _fmt(row["arch"]),
                    row["created"],
                    _fmt(row["parent"]),
                    metrics,
                )
        out.print(t)


@app.command("show")
def show_cmd(
    ref: Annotated[str, typer.Argument(help="NAME, NAME:ALIAS or NAME:VERSION")],
    store: StoreOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """A version's manifest: architecture, targets, metrics, provenance, files and hashes."""
    with _errors(as_json):
        s = _open(store)
        info = s.resolve(ref)
        if as_json:
            _emit(info.model_dump(mode="json"))
            return
        ckpt = info.checkpoint
        t = Table(title=f"{info.ref}", show_header=False)
        t.add_column("field", style="bold")
        t.add_column("value", overflow="fold")
        t.add_row("aliases", ", ".join(info.aliases))
        t.add_row("created", info.created)
        t.add_row("parent", _fmt(info.parent))
        t.add_row("path", str(info.path))
        for key in ("arch", "config", "preprocess", "targets", "pretrained", "lora_merged", "training", "provenance"):
            if key in ckpt:
                t.add_row(key, _fmt(ckpt[key]))
        for k, v in _flat_metrics(ckpt.get("metrics")):
            t.add_row(f"metrics.{k}", _fmt(v))
        for fname, digest in info.files.items():
            t.add_row(f"sha256 {fname}", digest)
        out.print(t)


@app.command("alias")
def alias_cmd(name: str, alias: str, version: str, store: StoreOpt = None, as_json: JsonOpt = False) -> None:
    """Point ALIAS of model NAME at VERSION (e.g. `alias tacvit production 3`)."""
    with _errors(as_json):
        s = _open(store)
        s.set_alias(name, alias, version)
        if as_json:
            _emit({"name": name, "alias": alias, "version": version, "aliases": s.aliases(name)})
        else:
            out.print(f"{name}:{alias} -> {version}")


@app.command("unalias")
def unalias_cmd(name: str, alias: str, store: StoreOpt = None, as_json: JsonOpt = False) -> None:
    """Remove ALIAS from model NAME."""
    with _errors(as_json):
        s = _open(store)
        s.remove_alias(name, alias)
        if as_json:
            _emit({"name": name, "removed": alias, "aliases": s.aliases(name)})
        else:
            out.print(f"removed {name}:{alias}")


@app.command("verify")
def verify_cmd(
    ref: Annotated[str | None, typer.Argument(help="NAME[:REF] to verify; everything if omitted")] = None,
    fix: Annotated[bool, typer.Option("--fix", help="also delete leftovers of crashed publishes in .tmp/")] = False,
    store: StoreOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Recompute every sha256 and check every safetensors header; exit 1 naming each failure."""
    with _errors(as_json):
        s = _open(store)
        cleaned: list[str] = []
        if ref is not None:
            name, _ = parse_ref(ref)
            if fix:
                cleaned = s.clean_tmp()
            try:
                info = s.resolve(ref)
                s.verify(info.name, info.version)
                s.verify_chain(info.name, info.version)
                results = [{"subject": info.ref, "ok": True, "error": None}]
            except StoreError as exc:
                results = [{"subject": ref, "ok": False, "error": str(exc)}]
        else:
            if fix:
                cleaned = s.clean_tmp()
            results = [r.model_dump() for r in s.verify_all()]
        pending = s.pending_tmp()
        failed = [r for r in results if not r["ok"]]
        if as_json:
            _emit({"ok": not failed, "results": results, "cleaned_tmp": cleaned, "pending_tmp": pending})
        else:
            t = Table(title=f"verify {s.root}")
            t.add_column("subject")
            t.add_column("status")
            t.add_column("detail", overflow="fold")
            for r in results:
                t.add_row(r["subject"], "[green]ok[/]" if r["ok"] else "[bold red]FAILED[/]", r["error"] or "")
            out.print(t)
            if cleaned:
                out.print(f"removed {len(cleaned)} leftover(s) of crashed publishes from .tmp/")
            if pending:
                out.print(
                    f"{len(pending)} entr(y/ies) in .tmp/ (publishes in flight or crashed; "
                    "`verify --fix` removes the crashed ones)"
                )
            if not results:
                out.print("nothing to verify")
            for r in failed:
                # Most messages already start with the subject; don't say it twice.
                detail = r["error"] if r["error"].startswith(r["subject"]) else f"{r['subject']}: {r['error']}"
                err.print(f"[bold red]FAILED[/] {detail}", soft_wrap=True)
        if failed:
            raise typer.Exit(1)


@app.command("rm")
def rm_cmd(
    name: str,
    version: str,
    force: Annotated[bool, typer.Option("--force", help="remove even if aliases or sensors use it")] = False,
    store: StoreOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Delete version VERSION of NAME (refused while an alias or sensor points at it, unless --force)."""
    with _errors(as_json):
        s = _open(store)
        aliases, sensors = s.users_of(name, version)
        s.remove(name, version, force=force)
        if as_json:
            _emit({"removed": f"{name}:{version}", "dropped_aliases": aliases, "sensors_affected": sensors})
        else:
            out.print(f"removed {name}:{version}" + (f" (dropped aliases: {', '.join(aliases)})" if aliases else ""))
            if sensors:
                err.print(
                    f"warning: sensors {', '.join(sensors)} pointed at it and now resolve elsewhere or not at all"
                )


@app.command("publish")
def publish_cmd(
    name: str,
    folder: Annotated[Path, typer.Argument(help=f"checkpoint folder holding {WEIGHTS_FILE} and {MANIFEST_FILE}")],
    alias: Annotated[
        list[str],
        typer.Option("--alias", help="alias to point at the new version (repeatable); 'latest' is always set"),
    ] = [],  # noqa: B006
    parent: Annotated[str | None, typer.Option(help="parent version or reference")] = None,
    validate: Annotated[
        bool,
        typer.Option(
            "--validate/--no-validate",
            help="rebuild the model from the manifest and load the weights strictly before publishing",
        ),
    ] = True,
    store: StoreOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Publish a checkpoint folder as the next version of NAME (validated unless --no-validate)."""
    with _errors(as_json):
        s = _open(store, create=True)
        weights, mpath = folder / WEIGHTS_FILE, folder / MANIFEST_FILE
        for p in (weights, mpath):
            if not p.is_file():
                raise _Fail(f"{folder} is not a checkpoint folder: {p.name} is missing")
        if mpath.stat().st_size > MAX_JSON_BYTES:
            raise _Fail(f"{mpath} is larger than {MAX_JSON_BYTES} bytes")
        try:
            manifest = json.loads(mpath.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise _Fail(f"{mpath} is not valid JSON: {exc}") from None
        aliases = ("latest", *[a for a in alias if a != "latest"])
        check = None
        if validate:
            # The same check the service runs on upload: the architecture is rebuilt from the manifest, every
            # tensor name/shape must match and a blank frame must give finite outputs (imports torch).
            from tactile.checkpoint import validate_checkpoint as check
        info = s.publish(name, weights, manifest, parent=parent, aliases=aliases, validate=check)
        if as_json:
            _emit(info.model_dump(mode="json"))
        else:
            out.print(
                f"published {info.ref} (aliases: {', '.join(info.aliases)}; sha256 {info.files[WEIGHTS_FILE][:12]}...)"
            )


@app.command("sensors")
def sensors_cmd(store: StoreOpt = None, as_json: JsonOpt = False) -> None:
    """Sensor records: fingertip id, model reference, what it resolves to, overrides, notes."""
    with _errors(as_json):
        s = _open(store)
        rows = []
        for rec in s.list_sensors():
            try:
                resolved = s.resolve(rec.model).ref
            except StoreError as exc:
                resolved = None
                problem = str(exc)
            else:
                problem = None
            rows.append({**rec.model_dump(mode="json"), "resolves_to": resolved, "problem": problem})
        if as_json:
            _emit(rows)
            return
        if not rows:
            out.print("no sensors")
            return
        t = Table(title="sensors")
        for col in ("id", "model", "resolves to", "overrides", "notes", "created"):
            t.add_column(col, overflow="fold")
        for r in rows:
            t.add_row(
                r["id"],
                r["model"],
                r["resolves_to"] or f"[red]{r['problem']}[/]",
                _fmt(r["preprocess_overrides"] or None),
                r["notes"],
                r["created"],
            )
        out.print(t)


@app.command("sensor-put")
def sensor_put_cmd(
    sensor_id: Annotated[str, typer.Argument(metavar="ID")],
    model: Annotated[str, typer.Argument(help="model reference: NAME, NAME:ALIAS or NAME:VERSION")],
    notes: Annotated[str, typer.Option(help="free text")] = "",
    override: Annotated[
        list[str],
        typer.Option(
            "--override", help="preprocess override KEY=JSON, e.g. size=128 or 'bbox=[10,10,200,200]' (repeatable)"
        ),
    ] = [],  # noqa: B006
    store: StoreOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Create or replace a sensor record bound to a model reference."""
    with _errors(as_json):
        s = _open(store)
        overrides: dict[str, Any] = {}
        for item in override:
            key, sep, raw = item.partition("=")
            if not sep or not key:
                raise _Fail(f"--override {item!r}: expected KEY=VALUE")
            try:
                overrides[key] = json.loads(raw)
            except ValueError:
                overrides[key] = raw
        rec = s.put_sensor(SensorRecord(id=sensor_id, model=model, preprocess_overrides=overrides, notes=notes))
        if as_json:
            _emit(rec.model_dump(mode="json"))
        else:
            out.print(f"sensor {rec.id} -> {rec.model} ({s.resolve(rec.model).ref})")


@app.command("sensor-rm")
def sensor_rm_cmd(
    sensor_id: Annotated[str, typer.Argument(metavar="ID")], store: StoreOpt = None, as_json: JsonOpt = False
) -> None:
    """Delete a sensor record."""
    with _errors(as_json):
        s = _open(store)
        s.delete_sensor(sensor_id)
        if as_json:
            _emit({"removed": sensor_id})
        else:
            out.print(f"removed sensor {sensor_id}")


def main() -> None:  # pragma: no cover - console entry point alternative
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
