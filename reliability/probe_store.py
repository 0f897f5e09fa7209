"""The store under a real ``tactile-serve``: a 10,000-sensor table, a full disk, and force-removed versions.

    python reliability/probe_store.py [--sensors 10000] [--reps 3] [--cap-s 60] [--skip scale,full,remove]

Four parts, each against a fresh temporary store (``service/default_model/`` seeded, as at a first start):

* **reload**: in this process, the store-side cost of one service reload at ``--sensors`` sensors (what
  ``service/registry.py`` reads: ``list_sensors()`` and ``resolve(ref)`` per sensor), three times.
* **scale**: a server over ``--sensors`` sensor records (written as files in the store's format before it starts).
  Time from start to ready; size and time of ``GET /v1/sensors`` and ``GET /v2/health/ready``; for a new sensor
  (registered through the store API from this process, and through ``POST /v1/sensors``) the time until
  ``/v1/predict`` answers 200 for it, and for a deleted one (store API, and ``DELETE``) the time it is still served.
* **full**: a server whose store is on a small tmpfs (mounted here; skipped with the reason when mounting is not
  permitted), filled to the last byte: the status of a sensor registration, an alias move, an upload and a sensor
  deletion, whether the store changed, and the same requests again once space is freed.
* **remove**: a server with ``default`` versions 1 and 2 (production on 2) and a sensor pinned to ``default:2``;
  ``tactile-store rm default 2 --force``, then removal of version 1 as well: how long ``/v2/models/default/versions/2/infer``,
  the pinned sensor, a sensor on ``default``, ``/v1/models`` and readiness go on showing or serving the removed
  versions (polled every 0.1 s, up to ``--cap-s``).

Prints a table and writes ``reliability/results/probe_store.json``. Measures whatever the code does; no check fails.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reliability import rig  # noqa: E402

HEADERS = {"X-API-Key": rig.KEY}


def _until(pred, cap_s: float, interval: float = 0.05) -> float | None:
    """Seconds until ``pred()`` is true (None: not within ``cap_s``)."""
    t0 = time.perf_counter()
    while True:
        if pred():
            return round(time.perf_counter() - t0, 3)
        if time.perf_counter() - t0 > cap_s:
            return None
        time.sleep(interval)


def _seeded_store(root: Path, default_dir: Path):
    from model_store import ModelStore
    from service.seed import seed_store_if_empty

    store = ModelStore(root)
    seed_store_if_empty(store, default_dir)
    return store


def _bulk_sensors(store, n: int) -> None:
    """``n`` sensor records as files in the store's format (what put_sensor writes), then one put_sensor, so the
    generation moves; writing 10,000 through put_sensor would only add minutes of fsyncs to the set-up."""
    from model_store import SensorRecord

    for i in range(n):
        rec = SensorRecord(id=f"tip_{i:05d}", model="default:production" if i % 2 else "default", notes="probe")
        (store.root / "sensors" / f"{rec.id}.json").write_text(
            json.dumps(rec.model_dump(mode="json"), indent=2, sort_keys=True) + "\n"
        )
    store.put_sensor(SensorRecord(id="tip_last", model="default"))


def _count(root: Path) -> int:
    return sum(1 for p in (root / "sensors").iterdir() if p.name.endswith(".json"))


def _predict_status(http, sensor: str, frame_b64: str) -> int:
    try:
        return http.post("/v1/predict", json={"sensor": sensor, "frames": [frame_b64]}).status_code
    except Exception:  # noqa: BLE001 - a timeout counts as not served
        return 0


def part_reload(default_dir: Path, work: Path, n: int) -> dict:
    store = _seeded_store(work / "reload-store", default_dir)
    _bulk_sensors(store, n)
    from model_store import ModelStore

    reader = ModelStore(store.root)  # a fresh instance, as a starting service has
    per_sensor, per_ref, listing = [], [], []
    for _ in range(3):
        # As service/registry.py read it until bc97840: resolve(rec.model) for every sensor.
        t0 = time.perf_counter()
        for name in reader.list_models():
            reader.resolve(name)
            reader.aliases(name)
        for rec in reader.list_sensors():
            reader.resolve(rec.model)
        per_sensor.append(round(time.perf_counter() - t0, 3))
        # As it reads since bc97840: each distinct reference resolved once.
        t0 = time.perf_counter()
        seen = {}
        for rec in reader.list_sensors():
            if rec.model not in seen:
                seen[rec.model] = reader.resolve(rec.model).version
        per_ref.append(round(time.perf_counter() - t0, 3))
        t0 = time.perf_counter()
        reader.list_sensors()
        listing.append(round(time.perf_counter() - t0, 3))
    size = (store.root / "models" / "default" / "1" / "manifest.json").stat().st_size
    return {
        "sensors": _count(store.root),
        "reload_resolve_per_sensor_s": per_sensor,
        "reload_resolve_per_reference_s": per_ref,
        "list_sensors_s": listing,
        "manifest_bytes": size,
        "sensor_record_bytes": (store.root / "sensors" / "tip_00000.json").stat().st_size,
    }


def part_scale(default_dir: Path, work: Path, n: int, reps: int, cap_s: float, frame_b64: str) -> dict:
    import httpx

    from model_store import ModelStore, SensorRecord

    store = _seeded_store(work / "scale-store", default_dir)
    _bulk_sensors(store, n)
    t0 = time.perf_counter()
    server = rig.Server(store.root, default_dir, work / "scale.log")
    out: dict = {"sensors": _count(store.root)}
    try:
        server.wait_ready(timeout=max(120.0, cap_s))
        out["start_to_ready_s"] = round(time.perf_counter() - t0, 2)
        with httpx.Client(base_url=server.http, timeout=120, headers=HEADERS) as http:
            t = time.perf_counter()
            r = http.get("/v1/sensors")
            out["get_sensors"] = {
                "status": r.status_code,
                "bytes": len(r.content),
                "s": round(time.perf_counter() - t, 3),
                "items": len(r.json()) if r.status_code == 200 else None,
                "total_header": r.headers.get("X-Total-Count"),
            }
            # Every page, where the listing is paged (X-Next-Offset): what a client reading the whole table pays.
            t, pages, total_bytes, items, nxt = (
                time.perf_counter(),
                1,
                len(r.content),
                len(r.json()),
                r.headers.get("X-Next-Offset"),
            )
            while nxt is not None and r.status_code == 200 and pages < 10_000:
                r = http.get("/v1/sensors", params={"offset": nxt, "limit": 1000})
                pages, total_bytes, items, nxt = (
                    pages + 1,
                    total_bytes + len(r.content),
                    items + len(r.json()),
                    r.headers.get("X-Next-Offset"),
                )
            out["get_sensors_all_pages"] = {
                "pages": pages,
                "items": items,
                "bytes": total_bytes,
                "s": round(time.perf_counter() - t + out["get_sensors"]["s"], 3),
            }
            t = time.perf_counter()
            r = http.get("/v2/health/ready")
            out["ready"] = {"status": r.status_code, "bytes": len(r.content), "s": round(time.perf_counter() - t, 3)}
            rows = {"new_via_store_s": [], "new_via_post_s": [], "deleted_via_store_s": [], "deleted_via_delete_s": []}
            writer = ModelStore(store.root)
            for i in range(reps):
                sid = f"probe_store_{i}"
                writer.put_sensor(SensorRecord(id=sid, model="default"))
                rows["new_via_store_s"].append(_until(lambda: _predict_status(http, sid, frame_b64) == 200, cap_s))
                writer.delete_sensor(sid)
                rows["deleted_via_store_s"].append(_until(lambda: _predict_status(http, sid, frame_b64) != 200, cap_s))
                sid = f"probe_api_{i}"
                r = http.post("/v1/sensors", json={"id": sid, "model": "default"})
                assert r.status_code == 201, r.text
                rows["new_via_post_s"].append(_until(lambda: _predict_status(http, sid, frame_b64) == 200, cap_s))
                r = http.delete(f"/v1/sensors/{sid}")
                assert r.status_code == 204, r.text
                rows["deleted_via_delete_s"].append(_until(lambda: _predict_status(http, sid, frame_b64) != 200, cap_s))
            out.update(rows)
        out["rss_mib"] = round(server.rss_mib(), 1)
    finally:
        server.stop()
    return out


def _snapshot(root: Path) -> dict:
    from model_store import ModelStore

    files = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if rel == ".lock" or rel.startswith(".tmp/") or rel.startswith("calibrations"):
            continue
        files[rel] = "<dir>" if p.is_dir() else p.read_bytes()
    return {"files": files, "generation": ModelStore(root).generation()}


def _fill(path: Path) -> int:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    written = 0
    for size in (1 << 20, 65536, 4096, 512, 1):
        try:
            while True:
                written += os.write(fd, b"\0" * size)
        except OSError:
            pass
    os.close(fd)
    return written


def part_full(default_dir: Path, work: Path, size_mb: int) -> dict:
    import httpx

    mnt = work / "small"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(mnt)], capture_output=True, text=True
    )
    if r.returncode != 0:
        return {"skipped": f"cannot mount a tmpfs: {r.stderr.strip() or r.returncode}"}
    out: dict = {"tmpfs_mb": size_mb}
    server = None
    try:
        store = _seeded_store(mnt / "store", default_dir)
        server = rig.Server(store.root, default_dir, work / "full.log")
        server.wait_ready()
        ckpt = {
            "file": ("model.safetensors", (default_dir / "model.safetensors").read_bytes()),
            "manifest": ("manifest.json", (default_dir / "manifest.json").read_bytes()),
        }

        def requests(http) -> dict:
            res = {}
            r = http.post("/v1/sensors", json={"id": "full_tip", "model": "default"})
            res["POST /v1/sensors"] = (r.status_code, r.json().get("code"))
            r = http.put("/v1/models/default/aliases/staging", json={"version": "1"})
            res["PUT alias staging"] = (r.status_code, r.json().get("code") if r.status_code >= 400 else None)
            r = http.post("/v1/models/default/versions", files=ckpt, data={"aliases": "latest"})
            res["POST upload version"] = (r.status_code, r.json().get("code") if r.status_code >= 400 else None)
            r = http.delete("/v1/sensors/sim_tip_1")
            res["DELETE /v1/sensors/sim_tip_1"] = (
                r.status_code,
                r.json().get("code") if r.status_code >= 400 else None,
            )
            res["GET /v2/health/ready"] = (http.get("/v2/health/ready").status_code, None)
            return res

        with httpx.Client(base_url=server.http, timeout=120, headers=HEADERS) as http:
            filler = mnt / "filler"
            out["filler_bytes"] = _fill(filler)
            before = _snapshot(store.root)
            out["while_full"] = requests(http)
            r = http.post("/v1/sensors", json={"id": "full_tip", "model": "default"})
            out["while_full_example_body"] = r.json()
            after = _snapshot(store.root)
            out["store_changed_while_full"] = sorted(
                {
                    k
                    for k in before["files"].keys() | after["files"].keys()
                    if before["files"].get(k) != after["files"].get(k)
                }
            )
            out["generation_changed_while_full"] = before["generation"] != after["generation"]
            filler.unlink()
            out["after_freeing_space"] = requests(http)
    finally:
        if server is not None:
            server.stop()
        subprocess.run(["umount", str(mnt)], check=False)
    return out


def part_remove(default_dir: Path, work: Path, cap_s: float, frame_b64: str) -> dict:
    import httpx

    from model_store import SensorRecord

    store = _seeded_store(work / "remove-store", default_dir)
    manifest = json.loads((default_dir / "manifest.json").read_text())
    store.publish("default", default_dir / "model.safetensors", manifest, aliases=("latest", "production"))
    store.put_sensor(SensorRecord(id="pinned_v2", model="default:2"))
    server = rig.Server(
        store.root, default_dir, work / "remove.log", TACTILE_RELOAD_POLL_S="1", TACTILE_UNLOAD_GRACE_S="2"
    )
    oip = {"inputs": [{"name": "frames", "shape": [1], "datatype": "BYTES", "data": [frame_b64]}]}
    out: dict = {}
    cli = Path(sys.executable).with_name("tactile-store")
    try:
        server.wait_ready()
        with httpx.Client(base_url=server.http, timeout=60, headers=HEADERS) as http:

            def probe() -> dict:
                p = http.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": [frame_b64]})
                ready = http.get("/v2/health/ready").json()
                models = http.get("/v1/models").json()
                return {
                    "v2_infer": http.post("/v2/models/default/versions/2/infer", json=oip).status_code,
                    "v1_infer": http.post("/v2/models/default/versions/1/infer", json=oip).status_code,
                    "default_infer": http.post("/v2/models/default/infer", json=oip).status_code,
                    "pinned_v2_predict": _predict_status(http, "pinned_v2", frame_b64),
                    "sim_tip_0_predict": p.status_code,
                    "sim_tip_0_version": p.json().get("version") if p.status_code == 200 else None,
                    "sim_tip_0_error": p.json().get("error", "")[:120] if p.status_code != 200 else None,
                    "ready_status": "ready" if ready.get("ready") else "not ready",
                    "ready_lists": sorted(f"{m.get('model')}:{m.get('version')}" for m in ready.get("models", [])),
                    "v1_models_versions": {m["name"]: m["versions"] for m in models}
                    if isinstance(models, list)
                    else models,
                }

            _until(lambda: probe()["sim_tip_0_version"] == "2", 30, 0.2)
            out["before"] = probe()

            def watch(label: str, args: list[str]) -> None:
                r = subprocess.run([str(cli), *args, "--store", str(store.root)], capture_output=True, text=True)
                t0 = time.perf_counter()
                first = probe()
                changes: dict = {}
                last = first
                while time.perf_counter() - t0 < cap_s:
                    now = probe()
                    for k, v in now.items():
                        if v != first[k] and k not in changes:
                            changes[k] = round(time.perf_counter() - t0, 2)
                    last = now
                    if len(changes) == len(first):
                        break
                    time.sleep(0.1)
                out[label] = {
                    "cli": f"{r.returncode} {r.stderr.strip()[:160]}",
                    "right_after": first,
                    "changed_after_s": changes,
                    "after_cap_or_all_changed": last,
                    "watched_s": round(time.perf_counter() - t0, 1),
                }

            watch("rm default 2 --force", ["rm", "default", "2", "--force"])
            watch("rm default 1 --force (no versions left)", ["rm", "default", "1", "--force"])
    finally:
        server.stop()
    return out


def table(result: dict) -> str:
    lines = ["| part | measure | value |", "|---|---|---|"]
    for part, data in result["parts"].items():
        if not isinstance(data, dict):
            continue
        for k, v in data.items():
            if isinstance(v, dict) and part == "remove":
                if "changed_after_s" in v:
                    lines.append(f"| {part} | {k}: cli | {v['cli']} |")
                    lines.append(f"| {part} | {k}: right after | {json.dumps(v['right_after'])} |")
                    lines.append(f"| {part} | {k}: first change after (s) | {json.dumps(v['changed_after_s'])} |")
                    lines.append(
                        f"| {part} | {k}: at end ({v['watched_s']} s) | {json.dumps(v['after_cap_or_all_changed'])} |"
                    )
                else:
                    lines.append(f"| {part} | {k} | {json.dumps(v)} |")
                continue
            lines.append(f"| {part} | {k} | {json.dumps(v, default=str)} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sensors", type=int, default=10_000)
    ap.add_argument("--reps", type=int, default=3, help="new/deleted sensor measurements per way")
    ap.add_argument("--cap-s", type=float, default=60.0, help="longest wait for one change to show")
    ap.add_argument("--tmpfs-mb", type=int, default=16)
    ap.add_argument("--skip", default="", help="comma-separated parts to leave out: reload, scale, full, remove")
    ap.add_argument("--out", default=str(rig.RESULTS / "probe_store.json"))
    args = ap.parse_args()
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}

    work = rig.workdir(None)
    default_dir, model_desc = rig.default_model_dir(work)
    frame = rig.tip_frames("sim_tip_0", model_desc.startswith("service/default_model"), n=1)[0]
    frame_b64 = base64.b64encode(frame).decode()
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=rig.REPO, capture_output=True, text=True
    ).stdout.strip()
    result = {"command": " ".join(sys.argv), "commit": commit, "model": model_desc, "parts": {}}
    t_all = time.perf_counter()
    try:
        for name, fn in (
            ("reload", lambda: part_reload(default_dir, work, args.sensors)),
            ("scale", lambda: part_scale(default_dir, work, args.sensors, args.reps, args.cap_s, frame_b64)),
            ("full", lambda: part_full(default_dir, work, args.tmpfs_mb)),
            ("remove", lambda: part_remove(default_dir, work, args.cap_s, frame_b64)),
        ):
            if name in skip:
                continue
            t = time.perf_counter()
            try:
                result["parts"][name] = fn()
            except Exception as e:  # noqa: BLE001 - record what broke and go on with the next part
                result["parts"][name] = {"error": f"{type(e).__name__}: {e}"}
            result["parts"][name]["wall_s"] = round(time.perf_counter() - t, 1)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result["wall_s"] = round(time.perf_counter() - t_all, 1)
    result["machine"] = {"cpus": os.cpu_count(), "loadavg": [round(x, 2) for x in os.getloadavg()]}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=str))
    print(table(result))
    print(f"wall {result['wall_s']} s; results: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
