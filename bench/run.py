"""The serving benchmark: tactile-serve against a naive FastAPI server and LitServe, on the same models and load.

    pip install -e .[bench]
    python bench/run.py [--quick] [--out bench/results] [--models vit_b16_224,default] [--servers ...]

Each server is started as a subprocess on 127.0.0.1 (a free port), driven by the same load from this process, and
stopped before the next one starts, so no two servers compete for the cores:

- (a) ``naive``: ``bench/naive_server.py``, FastAPI calling the eager fp32 model once per request;
- (b) ``litserve``: ``bench/litserve_server.py``, LitServe batching requests (max 16, 10 ms) on the eager fp32 model;
- (c) ``tactile-serve``: the real CLI on a temporary store seeded with the checkpoint, with its default settings
  (fp32, torch threads = cores - 1), and ``tactile-serve-fast`` with the settings docs/performance.md recommends
  (``TACTILE_TORCH_THREADS=1`` for the CNN; ``TACTILE_PRECISION=bf16-weights`` with every core for TacViT).

Models: ``vit_b16_224`` (TacViT ViT-B/16 at 224 px, random weights, LoRA merged) and ``default`` (the shipped
``service/default_model/`` when it exists, else an untrained ``simple_cnn`` at 128 px). Frames are real TacTip
images from the shared data folder when present (else synthetic raw frames).

Load shapes: HTTP batch posts (closed loop) at several concurrencies and batch sizes; the hand rig (5 fingertips
at 60 Hz: WebSocket hand socket for tactile-serve, one HTTP request per frame for the peers, which have no
streaming input) with sent / answered / dropped counts and client-side end-to-end latency; a sweep of WebSocket
streams at 60 Hz up to saturation (tactile-serve); and each model's in-process throughput (decode + preprocess +
model, and the model alone) for the HTTP-overhead ratio. Server CPU% (100 = one core) and RSS (with children)
are sampled with psutil during every load. Before any server, ``bench/jitter.py`` measures the machine's own latency
floor (CPU gaps on every core, and a no-work echo server under the same rig client), printed above the table.

Writes ``results.json`` (machine facts, every cell with its load average), ``results.csv`` and ``sweep.png`` under
``--out``, and prints the side-by-side table. The machine may be shared: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import jitter  # noqa: E402
from bench.common import (  # noqa: E402
    REPO,
    HttpClientSpec,
    ResourceMeter,
    Server,
    b64,
    bench_frames,
    free_port,
    http_load,
    http_streams,
    loadavg,
    machine_facts,
    make_bench_checkpoint,
    ws_streams,
)
from service.settings import usable_cpus  # noqa: E402

SERVERS = ("naive", "litserve", "tactile-serve", "tactile-serve-fast")
# The settings docs/performance.md recommends: bf16 weights and every core for TacViT (compute-bound: the second
# thread gave ViT-B/16 1.7-1.9x on the idle 2-core box), one thread for the CNN (now also the service's default
# there: two OpenMP threads on two shared cores wait on each other); the CNN stays fp32 (bf16 moved its predictions
# past the accuracy bound on real held-back frames, see the doc).
FAST_ENV = {
    "tacvit": {"TACTILE_PRECISION": "bf16-weights", "TACTILE_TORCH_THREADS": str(usable_cpus())},
    "simple_cnn": {"TACTILE_PRECISION": "fp32", "TACTILE_TORCH_THREADS": "1"},
}


def fast_env(ckpt: Path) -> dict:
    arch = json.loads((ckpt / "manifest.json").read_text())["checkpoint"]["arch"]
    env = dict(FAST_ENV["simple_cnn" if arch.startswith("simple_cnn") else "tacvit"])
    # BENCH_FAST_THREADS=N overrides the fast variant's torch threads (e.g. 1 on a box shared with other jobs).
    if os.environ.get("BENCH_FAST_THREADS"):
        env["TACTILE_TORCH_THREADS"] = os.environ["BENCH_FAST_THREADS"]
    return env


SENSORS = [f"sim_tip_{i}" for i in range(5)]


def make_server(kind: str, ckpt: Path, work: Path, log_dir: Path) -> Server:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("TACTILE_")}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    log = log_dir / f"{kind}-{ckpt.parent.name}.log"
    if kind == "naive":
        cmd = [sys.executable, str(REPO / "bench" / "naive_server.py"), "--checkpoint", str(ckpt), "--port", str(port)]
        return Server(kind, cmd, env, port, "/health", log_path=log)
    if kind == "litserve":
        cmd = [
            sys.executable,
            str(REPO / "bench" / "litserve_server.py"),
            "--checkpoint",
            str(ckpt),
            "--port",
            str(port),
        ]
        return Server(kind, cmd, env, port, "/health", log_path=log)
    store = Path(tempfile.mkdtemp(prefix="store-", dir=work))
    env.update(TACTILE_DEFAULT_MODEL_DIR=str(ckpt), TACTILE_SHIPPED_MODELS="{}", TACTILE_LOG_LEVEL="WARNING")
    if kind == "tactile-serve-fast":
        env.update(fast_env(ckpt))
    exe = Path(sys.executable).with_name("tactile-serve")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-c", "from service.cli import main; main()"]
    cmd += ["--port", str(port), "--store", str(store)]
    return Server(kind, cmd, env, port, "/v2/health/ready", log_path=log)


def client_spec(kind: str, server: Server) -> HttpClientSpec:
    if kind.startswith("tactile"):
        return HttpClientSpec.tactile(server.base, SENSORS[0])  # through tactile_client, the same JSON body
    return HttpClientSpec(server.base + "/predict", lambda fr: {"frames": fr}, lambda js: len(js["predictions"]))


def in_process(ckpt: Path, frames: list[bytes], env: dict, seconds: float, batch: int = 16) -> dict:
    """The model's own throughput in this process with a server variant's settings: decode + preprocess + model
    sequentially (what calling the Predictor directly gives), and the model alone on preprocessed frames."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(int(env.get("TACTILE_TORCH_THREADS", threads)))
    try:
        return _in_process(ckpt, frames, env, seconds, batch)
    finally:
        torch.set_num_threads(threads)


def _in_process(ckpt: Path, frames: list[bytes], env: dict, seconds: float, batch: int) -> dict:
    import torch

    from tactile.frames import decode_frame
    from tactile.predictor import Predictor

    pred = Predictor.from_files(
        ckpt / "model.safetensors",
        ckpt / "manifest.json",
        precision=env.get("TACTILE_PRECISION", "fp32"),
        channels_last=env.get("TACTILE_CHANNELS_LAST", "false") == "true",
    )
    pred.warmup((1, batch))
    rng = np.random.default_rng(0)
    out = {"batch": batch, "loadavg": loadavg(), "settings": env, "threads": torch.get_num_threads()}
    for what in ("end_to_end", "model_only"):
        idx = rng.integers(0, len(frames), batch)
        processed = np.stack([pred.preprocess(decode_frame(frames[i])) for i in idx])
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds or n < 2 * batch:
            if what == "end_to_end":
                pred.predict([decode_frame(frames[i]) for i in idx])
            else:
                pred.predict_processed(processed)
            n += batch
        out[f"{what}_frames_per_s"] = round(n / (time.perf_counter() - t0), 2)
    del pred
    return out


def run_server(
    kind: str, model: str, ckpt: Path, frames: list[bytes], cfg: dict, work: Path, out_dir: Path
) -> list[dict]:
    from tqdm import tqdm

    server = make_server(kind, ckpt, work, out_dir / "logs")
    rows = []
    base = {"server": kind, "model": model}
    la0 = loadavg()
    try:
        server.start(timeout_s=cfg["ready_timeout_s"])
    except RuntimeError as e:
        print(f"  {kind}: {e}")
        return [{**base, "shape": "start", "error": str(e), "loadavg": la0}]
    rows.append({**base, "shape": "start", "ready_s": server.ready_s, "loadavg": la0})
    payloads = b64(frames)
    spec = client_spec(kind, server)
    try:
        # Warm the whole path once (first requests pay for lazy imports and allocator growth).
        http_load(spec, payloads, clients=1, batch=4, duration_s=0.1, max_requests=2)
        cells = cfg["http_cells"] + (cfg["http_cells_tactile"] if kind.startswith("tactile") else [])
        for clients, batch in tqdm(cells, desc=f"{model} {kind} http", unit="cell", leave=False):
            la = loadavg()
            with ResourceMeter(server) as m:
                r = http_load(
                    spec,
                    payloads,
                    clients=clients,
                    batch=batch,
                    duration_s=cfg["cell_s"],
                    max_requests=cfg["max_requests"],
                    timeout_s=cfg["cell_s"] + cfg["grace_s"],
                )
            rows.append({**base, **r, "cpu_pct": m.cpu_pct, "rss_mb": m.rss_mb, "loadavg": la})
        # The hand rig: 5 fingertips at 60 Hz.
        la = loadavg()
        with ResourceMeter(server) as m:
            if kind.startswith("tactile"):
                r = ws_streams(
                    server.port, SENSORS, frames, streams=5, rate_hz=60.0, duration_s=cfg["rig_s"], hand_socket=True
                )
            else:
                r = http_streams(spec, payloads, streams=5, rate_hz=60.0, duration_s=cfg["rig_s"])
        rows.append({**base, **r, "shape": "rig", "cpu_pct": m.cpu_pct, "rss_mb": m.rss_mb, "loadavg": la})
        if kind.startswith("tactile"):
            for n in tqdm(cfg["sweep_streams"], desc=f"{model} {kind} streams", unit="cell", leave=False):
                la = loadavg()
                with ResourceMeter(server) as m:
                    r = ws_streams(server.port, SENSORS, frames, streams=n, rate_hz=60.0, duration_s=cfg["sweep_s"])
                rows.append({**base, **r, "shape": "sweep", "cpu_pct": m.cpu_pct, "rss_mb": m.rss_mb, "loadavg": la})
                if r["answered_per_s"] < 0.5 * n * 60 and n >= 5:
                    break  # well past saturation: more streams only add drops
    finally:
        server.stop()
    return rows


def per_cpu(frames_per_s, cpu_pct):
    """Frames per CPU-second of the server: on a shared box a process's share of the cores varies with its number
    of runnable threads, so this is the fairer efficiency figure between servers."""
    if not frames_per_s or not cpu_pct:
        return "-"
    return round(frames_per_s / (cpu_pct / 100.0), 1)


def table(rows: list[dict], inproc: dict) -> str:
    """The side-by-side table: one line per model and load shape, one column group per server."""
    servers = [s for s in SERVERS if any(r["server"] == s for r in rows)]
    lines = []
    for model in dict.fromkeys(r["model"] for r in rows):
        lines.append(f"\n## {model}")
        ip = inproc.get(model, {})
        for variant, v in ip.items():
            lines.append(
                f"in-process ({variant}, batch {v['batch']}): decode+preprocess+model {v['end_to_end_frames_per_s']} fr/s, "
                f"model alone {v['model_only_frames_per_s']} fr/s (load {v['loadavg']})"
            )
        lines.append("| load | " + " | ".join(servers) + " |")
        lines.append("| --- | " + " | ".join("---" for _ in servers) + " |")
        starts = {r["server"]: r for r in rows if r["model"] == model and r["shape"] == "start"}
        lines.append(
            "| ready s | "
            + " | ".join(
                str(starts.get(s, {}).get("ready_s", starts.get(s, {}).get("error", "-")))[:40] for s in servers
            )
            + " |"
        )
        keys = []
        for r in rows:
            if r["model"] != model or r["shape"] == "start":
                continue
            k = (r["shape"], r.get("clients"), r.get("batch"), r.get("streams"))
            if k not in keys:
                keys.append(k)
        for k in keys:
            shape, c, b, n = k
            label = (
                f"HTTP {c} clients x {b} fr"
                if shape == "http"
                else ("rig 5 x 60 Hz" if shape == "rig" else f"{n} WS streams x 60 Hz")
            )
            cells = []
            for s in servers:
                r = next(
                    (
                        r
                        for r in rows
                        if r["model"] == model
                        and r["server"] == s
                        and (r["shape"], r.get("clients"), r.get("batch"), r.get("streams")) == k
                    ),
                    None,
                )
                if r is None:
                    cells.append("-")
                elif shape == "http":
                    cells.append(
                        f"{r['frames_per_s']} fr/s ({per_cpu(r['frames_per_s'], r['cpu_pct'])} per CPU-s), "
                        f"p50 {r['p50_ms']} / p99 {r['p99_ms']} ms, CPU {r['cpu_pct']}%, "
                        f"{r['rss_mb']} MB" + (f", {r['errors']} err" if r["errors"] else "")
                    )
                else:
                    # "unanswered": the client stopped waiting (no answer for 15 s), not a frame the server lost.
                    cells.append(
                        f"{r['answered']}/{r['offered']} answered, {r['dropped']} dropped"
                        + (f", {r['lost']} unanswered" if r.get("lost") else "")
                        + f", p50 {r['p50_ms']} / p99 {r['p99_ms']} ms, CPU {r['cpu_pct']}%, {r['rss_mb']} MB"
                    )
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(dict.fromkeys(r["model"] for r in rows))
    fig, axes = plt.subplots(len(models), 2, figsize=(11, 3.8 * len(models)), squeeze=False)
    for i, model in enumerate(models):
        ax, bx = axes[i]
        for s in ("tactile-serve", "tactile-serve-fast"):
            sw = sorted(
                (r for r in rows if r["model"] == model and r["server"] == s and r["shape"] == "sweep"),
                key=lambda r: r["streams"],
            )
            if sw:
                x = [r["streams"] for r in sw]
                ax.plot(x, [r["answered_per_s"] for r in sw], "o-", label=f"{s} answered fr/s")
                ax.plot(x, [r["streams"] * 60 for r in sw], ":", color="grey")
                ax2 = ax.twinx() if not hasattr(ax, "_twin") else ax._twin
                ax._twin = ax2
                ax2.plot(x, [r["p99_ms"] or np.nan for r in sw], "s--", label=f"{s} p99 ms", alpha=0.7)
                ax2.set_ylabel("end-to-end p99 (ms)")
                ax2.set_yscale("log")
        ax.set_title(f"{model}: WebSocket streams at 60 Hz (dotted: offered)")
        ax.set_xlabel("streams")
        ax.set_ylabel("answered frames/s")
        ax.legend(loc="upper left", fontsize=7)
        if hasattr(ax, "_twin"):
            ax._twin.legend(loc="lower right", fontsize=7)
        for s in SERVERS:
            pts = sorted(
                (r["batch"], r["frames_per_s"], r["p99_ms"])
                for r in rows
                if r["model"] == model and r["server"] == s and r["shape"] == "http" and r["clients"] == 4
            )
            if pts:
                bx.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=s)
        bx.set_xscale("log", base=2)
        bx.set_title(f"{model}: HTTP, 4 clients: frames/s vs frames per request")
        bx.set_xlabel("frames per request")
        bx.set_ylabel("frames/s")
        bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a few seconds per cell (iteration); the full run is ~15 min")
    ap.add_argument("--out", default=str(REPO / "bench" / "results"), help="where results.json/csv and sweep.png go")
    ap.add_argument("--models", default="vit_b16_224,default", help="vit_b16_224 and/or default")
    ap.add_argument("--servers", default=",".join(SERVERS), help="subset of " + ",".join(SERVERS))
    ap.add_argument(
        "--default-model",
        help="checkpoint folder for 'default' (default: service/default_model/ or an untrained simple_cnn 128)",
    )
    ap.add_argument("--from-json", help="only render table.md and sweep.png again from an earlier results.json")
    args = ap.parse_args()
    if args.from_json:
        res = json.loads(Path(args.from_json).read_text())
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        plot(res["rows"], out / "sweep.png")
        text = table(res["rows"], res["in_process"])
        facts = res["machine"]
        (out / "table.md").write_text(
            f"machine: {facts['cpu_model']}, {facts['cpus']} CPUs, torch {facts['torch']}, load average at start "
            f"{facts['loadavg']}, at end {res['loadavg_end']}; {res['elapsed_s']} s; frames: {res['frames']}\n"
            f"models: {json.dumps(res['models'])}\nfast settings: {json.dumps(res['fast_settings'])}\n"
            + (jitter.describe(res["noise_floor"]) + "\n" if res.get("noise_floor") else "")
            + f"{text}\n"
        )
        print(text)
        return
    servers = args.servers.split(",")
    bad = [s for s in servers if s not in SERVERS]
    if bad:
        ap.error(f"unknown servers {bad}")
    if args.quick:
        cfg = dict(
            cell_s=3.0,
            grace_s=20.0,
            max_requests=400,
            rig_s=4.0,
            sweep_s=3.0,
            sweep_streams=[1, 5, 10],
            http_cells=[(1, 1), (8, 1), (4, 16)],
            http_cells_tactile=[],
            inproc_s=3.0,
            ready_timeout_s=300,
        )
    else:
        cfg = dict(
            cell_s=5.0,
            grace_s=30.0,
            max_requests=2000,
            rig_s=10.0,
            sweep_s=5.0,
            sweep_streams=[1, 2, 5, 10, 20],
            http_cells=[(1, 1), (4, 1), (8, 1), (1, 16), (4, 16)],
            http_cells_tactile=[(4, 4)],
            inproc_s=5.0,
            ready_timeout_s=400,
        )
    out = Path(args.out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="tactile-bench-"))
    facts = machine_facts()
    frames, frame_source = bench_frames(64)
    print(
        f"machine: {facts['cpu_model']}, {facts['cpus']} CPUs (AMX bf16: {facts['amx_bf16']}), torch {facts['torch']} "
        f"({facts['torch_threads']} threads), load average {facts['loadavg']}\nframes: {frame_source}"
    )

    ckpts: dict[str, Path] = {}
    for model in args.models.split(","):
        if model == "vit_b16_224":
            ckpts[model] = make_bench_checkpoint(work / "vit_b16_224" / "ckpt", "tacvit_b16_224", 224)
        elif model == "default":
            shipped = Path(args.default_model) if args.default_model else REPO / "service" / "default_model"
            if (shipped / "model.safetensors").is_file() and (shipped / "sensors.json").is_file():
                ckpts[model] = shipped
            else:
                ckpts[model] = make_bench_checkpoint(work / "default" / "ckpt", "simple_cnn", 128)
        else:
            ap.error(f"unknown model {model!r}")
    model_desc = {}
    for m, p in ckpts.items():
        man = json.loads((p / "manifest.json").read_text())["checkpoint"]
        model_desc[m] = {
            "checkpoint": str(p),
            "arch": man["arch"],
            "size": man["preprocess"]["size"],
            "trained": bool(man.get("metrics", {}).get("val_mae")) and "untrained" not in str(man.get("provenance")),
        }

    rows: list[dict] = []
    inproc: dict = {}
    t_start = time.perf_counter()
    # The machine's own latency floor first, with the same rig client: every p99 below sits on top of it.
    floor = jitter.measure(*((4.0, 5.0) if args.quick else (8.0, 10.0)), payloads=frames)
    print(jitter.describe(floor), flush=True)
    for model, ckpt in ckpts.items():
        inproc[model] = {}
        for variant, env in (("fp32", {}), ("fast", fast_env(ckpt))):
            inproc[model][variant] = in_process(ckpt, frames, env, cfg["inproc_s"])
        for kind in servers:
            print(f"{model}: {kind} ...", flush=True)
            rows.extend(run_server(kind, model, ckpt, frames, cfg, work, out))
    elapsed = round(time.perf_counter() - t_start, 1)

    result = {
        "machine": facts,
        "loadavg_end": loadavg(),
        "elapsed_s": elapsed,
        "quick": args.quick,
        "config": cfg,
        "frames": frame_source,
        "models": model_desc,
        "fast_settings": {m: fast_env(p) for m, p in ckpts.items()},
        "noise_floor": floor,
        "in_process": inproc,
        "rows": rows,
    }
    (out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    fields = [
        "model",
        "server",
        "shape",
        "transport",
        "clients",
        "batch",
        "streams",
        "rate_hz",
        "frames_per_s",
        "answered_per_s",
        "offered",
        "answered",
        "dropped",
        "lost",
        "p50_ms",
        "p99_ms",
        "cpu_pct",
        "rss_mb",
        "ready_s",
        "errors",
        "loadavg",
    ]
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({**r, "loadavg": " ".join(map(str, r.get("loadavg", [])))})
    plot(rows, out / "sweep.png")
    text = table(rows, inproc)
    (out / "table.md").write_text(
        f"machine: {facts['cpu_model']}, {facts['cpus']} CPUs, torch {facts['torch']}, load average at start "
        f"{facts['loadavg']}, at end {result['loadavg_end']}; {elapsed} s; frames: {frame_source}\n"
        f"models: {json.dumps(model_desc)}\nfast settings: {json.dumps(result['fast_settings'])}\n"
        f"{jitter.describe(floor)}\n{text}\n"
    )
    print(text)
    print(
        f"\nwrote {out / 'results.json'}, {out / 'results.csv'}, {out / 'table.md'}, {out / 'sweep.png'} ({elapsed} s; "
        f"load average at end {result['loadavg_end']})"
    )


if __name__ == "__main__":
    main()
