"""Faults under load: the five-fingertip rig streams while the store changes under it and bad clients misbehave.

    python reliability/faults.py [--baseline-s 30] [--fault-s 90] [--rate 150] [--every-s 3]

Phase 1 (baseline): five fingertips at ``rate / 5`` Hz each. Phase 2 (faults), the five keep streaming while
* an engineer uploads a new version through the API every ``--every-s`` seconds and moves ``production`` to it
  (the fingertips follow the alias without reconnecting);
* every 4th cycle the upload is corrupted on disk right after it was published (a file tampered after publish),
  then production is moved to it: the reload must refuse it and the previous version keep serving;
* every 5th cycle a version folder with a wrong hash is written straight into the store and production moved to it;
* a slow consumer streams frames at 30 Hz and never reads an answer;
* a flooder sends frames as fast as its socket takes them.
Reports the five fingertips' p50/p99 in each phase against the budget (``--budget-factor`` x the baseline p99,
at least baseline + ``--budget-slack-ms``), sent/answered/dropped/lost, version switches seen, refused versions,
server RSS, and the 5xx the server counted. Writes reliability/results/faults.json and
docs/figures/reliability_faults.png. Exit 1 if a check fails.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import os
import stat
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reliability import rig  # noqa: E402


def _tamper(path: Path) -> None:
    os.chmod(path, stat.S_IRUSR | stat.S_IWUSR)  # published files are read-only
    data = bytearray(path.read_bytes())
    data[-16:] = bytes(b ^ 0xFF for b in data[-16:])
    path.write_bytes(bytes(data))


def _bad_hash_version(store_root: Path, version: str, src_dir: Path) -> None:
    vdir = store_root / "models" / "default" / version
    vdir.mkdir()
    weights = (src_dir / "model.safetensors").read_bytes()
    (vdir / "model.safetensors").write_bytes(weights)
    manifest = json.loads((src_dir / "manifest.json").read_text())
    manifest.update(
        name="default",
        version=version,
        created="2026-01-01T00:00:00Z",
        parent=None,
        files={"model.safetensors": hashlib.sha256(weights + b"x").hexdigest()},
    )
    (vdir / "manifest.json").write_text(json.dumps(manifest))


async def engineer(server: rig.Server, ckpts: list[Path], every_s: float, stop: asyncio.Event, events: list, t0: float):
    import httpx

    headers = {"X-API-Key": rig.KEY}
    cycle = 0
    async with httpx.AsyncClient(base_url=server.http, timeout=60, headers=headers) as http:
        while not stop.is_set():
            cycle += 1
            ck = ckpts[cycle % len(ckpts)]
            kind = "bad-hash folder" if cycle % 5 == 0 else "tampered after publish" if cycle % 4 == 0 else "good"
            try:
                if kind == "bad-hash folder":
                    # The next free number (the store's next publish skips it: it takes max(folders) + 1).
                    mdir = server.store / "models" / "default"
                    v = str(
                        max(
                            [int(p.name) for p in mdir.iterdir() if p.name.isdigit()]
                            + [int((mdir / ".last_version").read_text())]
                        )
                        + 1
                    )
                    await asyncio.to_thread(_bad_hash_version, server.store, v, ck)
                else:
                    files = {
                        "file": ("model.safetensors", (ck / "model.safetensors").read_bytes()),
                        "manifest": ("manifest.json", (ck / "manifest.json").read_bytes()),
                    }
                    # A version to be corrupted is published with no alias, so nothing loads it before the tamper.
                    r = await http.post(
                        "/v1/models/default/versions", files=files, data={"aliases": "" if kind != "good" else "latest"}
                    )
                    if r.status_code != 201:
                        events.append((time.monotonic() - t0, "upload refused", r.status_code, r.text[:200]))
                        await asyncio.sleep(every_s)
                        continue
                    v = r.json()["version"]
                    if kind == "tampered after publish":
                        await asyncio.to_thread(_tamper, server.store / "models" / "default" / v / "model.safetensors")
                r = await http.put("/v1/models/default/aliases/production", json={"version": v})
                events.append((time.monotonic() - t0, kind, v, r.status_code))
            except httpx.HTTPError as e:
                events.append((time.monotonic() - t0, "http error", type(e).__name__, 0))
            await asyncio.sleep(every_s)


async def flooder(base_url: str, sensor: str, frames: list[bytes], stop: asyncio.Event, stats: dict) -> None:
    """Send frames on ``sensor``'s stream as fast as the socket takes them (no pacing), reading every answer."""
    from tactile_client import AsyncTactileClient

    async with AsyncTactileClient(base_url) as tc, tc.stream(sensor, retries=0) as s:

        async def reader():
            while True:
                a = await s.recv(timeout=1.0)
                if a is not None:
                    stats["answered" if a.ok else "errors"] += 1
                    stats["dropped"] = max(stats["dropped"], a.dropped or 0)

        rx = asyncio.create_task(reader())
        i = 0
        try:
            while not stop.is_set():
                await s.send(frames[i % len(frames)])
                stats["sent"] += 1
                i += 1
                if i % 50 == 0:
                    await asyncio.sleep(0)  # let the other tasks of this client run
        finally:
            rx.cancel()
            await asyncio.gather(rx, return_exceptions=True)


def _bad_client(kind: str, base_url: str, sensor: str, frames: list[bytes], seconds: float, out, go) -> None:
    """A misbehaving client in its own process (so it cannot starve the rig's event loop): "flood" or "slow".

    It is started before the baseline and waits for ``go``: a spawned interpreter's start-up (imports on the
    2 shared cores) is the harness's cost, not the fault being measured, and must not land in the fault phase."""
    go.wait()

    async def main():
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(seconds, stop.set)
        if kind == "flood":
            stats = {"sent": 0, "answered": 0, "errors": 0, "dropped": 0}
            try:
                await flooder(base_url, sensor, frames, stop, stats)
            except Exception as e:  # noqa: BLE001 - report how the flooder's socket ended
                stats["ended"] = type(e).__name__
            return stats
        slow = rig.Stream(sensor)
        await rig.run_stream(base_url, slow, frames, 30, stop, read=False, drain_s=0)
        return {"sent": slow.sent, "disconnects": [r for _, r in slow.disconnects]}

    out.put(asyncio.run(main()))


async def run(server: rig.Server, ckpts: list[Path], args, frames: dict[str, list[bytes]]):
    import httpx

    async with httpx.AsyncClient(base_url=server.http, timeout=60, headers={"X-API-Key": rig.KEY}) as http:
        for sid in ("slow_tip", "flood_tip"):
            r = await http.post("/v1/sensors", json={"id": sid, "model": "default:production", "notes": "faults.py"})
            assert r.status_code == 201, r.text
        for _ in range(100):
            states = [(await http.get(f"/v1/sensors/{s}")).json()["status"] for s in ("slow_tip", "flood_tip")]
            if states == ["ready", "ready"]:
                break
            await asyncio.sleep(0.2)

    t0 = time.monotonic()
    stop_all, stop_faults = asyncio.Event(), asyncio.Event()
    streams = [rig.Stream(t) for t in rig.TIPS]
    tips = [
        asyncio.create_task(rig.run_stream(server.http, s, frames[s.sensor], args.rate / 5, stop_all)) for s in streams
    ]
    rss = []
    events: list = []
    slow = rig.Stream("slow_tip")
    flood = {"sent": 0, "answered": 0, "errors": 0, "dropped": 0}

    async def sample():
        while not stop_all.is_set():
            rss.append((time.monotonic() - t0, server.rss_mib()))
            await asyncio.sleep(1.0)

    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    go = ctx.Event()
    results = {k: ctx.Queue() for k in ("slow", "flood")}
    procs = {
        "slow": ctx.Process(
            target=_bad_client,
            args=(
                "slow",
                server.http,
                "slow_tip",
                frames["sim_tip_0"],
                args.fault_s,
                results["slow"],
                go,
            ),
        ),
        "flood": ctx.Process(
            target=_bad_client,
            args=(
                "flood",
                server.http,
                "flood_tip",
                frames["sim_tip_0"],
                args.fault_s,
                results["flood"],
                go,
            ),
        ),
    }
    for p in procs.values():
        p.start()  # they import during the warm-up below and then wait for `go`
    await asyncio.sleep(args.warmup_s)
    t0 = time.monotonic()  # the baseline starts only now: streams warm, helper processes idle
    sampler = asyncio.create_task(sample())
    await asyncio.sleep(args.baseline_s)
    t_faults = time.monotonic() - t0
    go.set()
    faults = [asyncio.create_task(engineer(server, ckpts, args.every_s, stop_faults, events, t0))]
    await asyncio.sleep(args.fault_s)
    stop_faults.set()
    t_end_faults = time.monotonic() - t0
    await asyncio.gather(*faults, return_exceptions=True)
    for k, p in procs.items():
        try:
            got = await asyncio.to_thread(results[k].get, True, 60)
        except Exception as e:  # noqa: BLE001
            got = {"error": f"no result ({type(e).__name__})"}
        (
            slow.__dict__.update(sent=got.get("sent", 0), disconnects=got.get("disconnects", []))
            if k == "slow"
            else flood.update(got)
        )
        await asyncio.to_thread(p.join, 30)
    stop_all.set()
    await asyncio.gather(*tips, sampler)
    async with httpx.AsyncClient(base_url=server.http, timeout=30) as http:
        model = (await http.get("/v1/models/default")).json()
        ready = (await http.get("/v2/health/ready")).json()
    return streams, rss, events, slow, flood, t0, t_faults, t_end_faults, model, ready


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--warmup-s", type=float, default=10, help="streams run and helper processes start before the baseline"
    )
    ap.add_argument("--baseline-s", type=float, default=30)
    ap.add_argument("--fault-s", type=float, default=90)
    ap.add_argument("--rate", type=float, default=150, help="frames/s over the five fingertips")
    ap.add_argument("--every-s", type=float, default=3.0, help="seconds between publishes / alias moves")
    ap.add_argument("--budget-factor", type=float, default=1.5)
    ap.add_argument("--budget-slack-ms", type=float, default=50.0)
    ap.add_argument("--figure", default=str(rig.FIGURES / "reliability_faults.png"))
    args = ap.parse_args()

    from tests.support import make_checkpoint

    work = rig.workdir(None)
    default_dir, model_desc = rig.default_model_dir(work)
    manifest = json.loads((default_dir / "manifest.json").read_text())["checkpoint"]
    cfg = {k: v for k, v in manifest["config"].items() if k not in ("num_targets",)}
    if manifest["arch"] == "simple_cnn":
        alternates = [
            make_checkpoint(
                work / f"alt{i}",
                arch="simple_cnn",
                size=manifest["preprocess"]["size"],
                seed=10 + i,
                **{k: cfg[k] for k in ("filters", "fc_units")},
            )
            for i in range(2)
        ]
    else:
        alternates = []  # the shipped model itself is re-published (same bytes, a new version each time)
    ckpts = [default_dir, *alternates]
    server = rig.Server(
        work / "store", default_dir, work / "serve.log", TACTILE_RELOAD_POLL_S="0.5", TACTILE_UNLOAD_GRACE_S="2"
    )
    try:
        server.wait_ready()
        frames = {t: rig.tip_frames(t, model_desc.startswith("service/default_model")) for t in rig.TIPS}
        (streams, rss, events, slow, flood, t0, t_f, t_e, model, ready) = asyncio.run(run(server, ckpts, args, frames))
        fivexx = rig.server_5xx(server.metrics())
        log_lines = [json.loads(x) for x in server.log.read_text().splitlines() if x.startswith("{")]
    finally:
        server.stop()

    def phase(s: rig.Stream, a: float, b: float) -> np.ndarray:
        return np.array([lat for t, lat, _ in s.latencies if a <= t - t0 < b]) * 1000

    base = np.concatenate([phase(s, 5, t_f) for s in streams])  # the first 5 s are warm-up
    during = np.concatenate([phase(s, t_f, t_e) for s in streams])
    base_p99, fault_p99 = float(np.percentile(base, 99)), float(np.percentile(during, 99))
    budget = max(args.budget_factor * base_p99, base_p99 + args.budget_slack_ms)
    per = [s.summary() for s in streams]
    refused = [x for x in log_lines if x.get("msg", "").startswith("model load failed")]
    bad_kinds = [e for e in events if e[1] in ("tampered after publish", "bad-hash folder")]
    served = sorted({v for s in streams for v in s.versions}, key=int)
    bad_versions = {str(e[2]) for e in bad_kinds}
    rss_arr = np.array([r for _, r in rss])
    result = {
        "command": " ".join(sys.argv),
        "model": model_desc,
        "phases_s": {"baseline": [0, t_f], "faults": [t_f, t_e]},
        "fingertips": per,
        "lost_total": sum(p["lost"] for p in per),
        "latency_ms": {
            "baseline_p50": float(np.percentile(base, 50)),
            "baseline_p99": base_p99,
            "faults_p50": float(np.percentile(during, 50)),
            "faults_p99": fault_p99,
            "budget_p99": budget,
        },
        "events": events,
        "refused_loads": [{"version": x.get("version"), "error": str(x.get("error"))[:200]} for x in refused],
        "versions_served_to_fingertips": served,
        "slow_consumer": {"sent": slow.sent, "socket_end": slow.disconnects},
        "flooder": flood,
        "rss_mib": {
            "min": float(rss_arr.min()),
            "max": float(rss_arr.max()),
            "baseline_end": float(np.median([r for t, r in rss if t < t_f][-5:])),
            "end": float(np.median(rss_arr[-5:])),
        },
        "server_5xx": fivexx,
        "final_model_state": {
            "versions": model["versions"],
            "aliases": model["aliases"],
            "last_error": model["last_error"],
            "status": model["status"],
        },
        "ready_at_end": ready.get("ready"),
    }
    plot(streams, rss, t0, t_f, t_e, events, budget, Path(args.figure), model_desc)
    path = rig.save_json("faults.json", result)
    checks = {
        "fingertips lost == 0": result["lost_total"] == 0,
        "fingertips' p99 within budget": fault_p99 <= budget,
        "no corrupt version ever served": not (bad_versions & set(served)),
        "every corrupt version refused": {str(x.get("version")) for x in refused} >= bad_versions,
        "no fingertip errors": all(not p["errors"] for p in per),
        "no 5xx": not fivexx,
        "memory bounded (max RSS < 1.5 x baseline)": rss_arr.max() < 1.5 * result["rss_mib"]["baseline_end"],
        "still ready": bool(ready.get("ready")),
    }
    print(
        json.dumps(
            {
                k: result[k]
                for k in (
                    "latency_ms",
                    "lost_total",
                    "versions_served_to_fingertips",
                    "flooder",
                    "slow_consumer",
                    "rss_mib",
                    "server_5xx",
                )
            },
            indent=1,
            default=float,
        )
    )
    print(
        f"events: {len(events)} ({sum(e[1] == 'good' for e in events)} good, {len(bad_kinds)} corrupt), refused loads {len(refused)}"
    )
    print(f"results: {path}; figure: {args.figure}")
    for name, ok in checks.items():
        print(f"  [{'ok' if ok else 'FAIL'}] {name}")
    return 0 if all(checks.values()) else 1


def plot(streams, rss, t0, t_f, t_e, events, budget, out: Path, model: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    w = rig.windows([x for s in streams for x in s.latencies], t0, 2.0)
    a1.plot([x[0] for x in w], [x[2] for x in w], color="tab:red", label="five fingertips p99 (2 s windows)")
    a1.plot([x[0] for x in w], [x[1] for x in w], color="tab:blue", label="p50")
    a1.axhline(budget, color="k", ls="--", lw=1, label="p99 budget")
    a1.axvspan(
        t_f, t_e, color="orange", alpha=0.12, label="faults: publishes, corrupt versions, slow consumer, flooder"
    )
    for t, kind, *_ in events:
        a1.axvline(t, color="tab:purple" if kind != "good" else "tab:gray", lw=0.6, alpha=0.6)
    a1.set_yscale("log")
    a1.set_ylabel("latency, ms (client)")
    a1.legend(fontsize=7, loc="upper left")
    a1.set_title(f"faults under load ({model}); grey: good publish + alias move, purple: corrupt version", fontsize=8)
    a2.plot([t for t, _ in rss], [r for _, r in rss], color="tab:green")
    a2.set_ylabel("server RSS, MiB")
    a2.set_xlabel("seconds")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
