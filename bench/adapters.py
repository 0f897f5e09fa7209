"""Calibrated fingertips served as adapters on one backbone: the hand, memory per sensor and TacViT-Ti (issue 13).

One run measures, on the same box:

1. **A hand of five calibrated fingertips** (``--rate`` Hz each, one hand socket, ``--seconds`` per configuration)
   through a real ``tactile-serve`` subprocess on a store built beforehand from the shipped default model
   (``service/default_model``, simple_cnn_lite 64 px): (a) five sensors bound to five adapter versions
   ``cal-<sensor>`` (one backbone, mixed-adapter batches), (b) the same five adapters merged and published as five
   full checkpoints ``full-<sensor>`` (five separately loaded models), (c) five sensors on the uncalibrated model.
   Answered, dropped, lost, p50/p99 (client end to end), and the server's CPU seconds per answered frame
   (psutil, i.e. /proc/<pid>/stat) as the cost; (a) and (b) are given as ratios to (c) from the same run. Beside it,
   in process, the model alone on a mixed batch of five: parent vs adapter bank vs five merged models.
2. **Memory and load time per additional sensor**: a fresh Python process per point loads 1, 10, 100 calibrated
   sensors either as adapters on one ``AdapterBank`` over the parent or as that many merged full checkpoints from the
   store (``load_version``), and reports RSS growth and load time.
3. **TacViT-Ti at 128 px** (``tacvit_ti16_128``, untrained, LoRA merged as ``tactile-train`` writes it): the hand
   with five LoRA r=4 adapters (plus head and affine) through the service, and a torch.profiler table of one
   mixed batch of five through the adapter bank (where the time goes).

Random adapter tensors (plausible sizes, every kind) stand in for fitted calibrations: cost does not depend on the
values. The box is shared: compare ratios within one run.

    python bench/adapters.py                      # the default run, about 5 minutes on 2 cores
    python bench/adapters.py --seconds 5 --vit-seconds 5 --counts 1 10   # a quick check
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import REPO, Server, free_port, machine_facts, ws_streams  # noqa: E402
from tactile.adapter_bank import random_cnn_adapter as cnn_adapter  # noqa: E402
from tactile.adapter_bank import random_lora_adapter as vit_adapter  # noqa: E402

SENSORS = [f"sim_tip_{i}" for i in range(5)]
# The five calibrations of the hand: what the closed-form fit and gradient fine-tuning publish for the CNN.
CNN_KINDS = ["head", "affine", "bn_stats+head", "bn_stats", "bn_params+convs+lora+head"]


# ---- adapters and stores --------------------------------------------------------------------------------------


def publish_parent(store, folder: Path) -> None:
    from tactile.checkpoint import validate_checkpoint

    manifest = json.loads((folder / "manifest.json").read_text())
    store.publish(
        "default",
        folder / "model.safetensors",
        manifest,
        aliases=("latest", "production"),
        validate=validate_checkpoint,
    )


def publish_adapter(store, sensor: str, cfg: dict, ten: dict, validate: bool = True) -> None:
    """``cal-<sensor>`` version 1: an adapter on ``default:1`` (as a calibration job publishes it)."""
    from safetensors.torch import save

    from tactile.calibration import ADAPTER_FORMAT, validate_adapter

    pinfo = store.resolve("default:1")
    manifest = {
        "checkpoint": store.manifest("default", "1")["checkpoint"],
        "adapter": {
            "format": ADAPTER_FORMAT,
            "kind": cfg["kind"],
            "parent": "default:1",
            "parent_sha256": pinfo.files["model.safetensors"],
            "sensor": sensor,
            "config": cfg,
        },
    }
    blob = save({k: v.contiguous() for k, v in ten.items()})
    store.publish(
        f"cal-{sensor}",
        blob,
        manifest,
        parent="default:1",
        aliases=("latest",),
        validate=validate_adapter(store) if validate else None,
    )


def publish_merged(store, sensor: str, work: Path, validate: bool = True, into=None) -> None:
    """``full-<sensor>`` version 1: the adapter ``cal-<sensor>`` merged into a plain checkpoint of the parent."""
    from tactile.calibration import load_version
    from tactile.checkpoint import save_checkpoint, validate_checkpoint

    model, meta, _ = load_version(store, f"cal-{sensor}", "1", merge=True)
    folder = save_checkpoint(model, meta, work / f"full-{sensor}")
    manifest = json.loads((folder / "manifest.json").read_text())
    (into or store).publish(
        f"full-{sensor}",
        folder / "model.safetensors",
        manifest,
        aliases=("latest",),
        validate=validate_checkpoint if validate else None,
    )


def build_store(
    root: Path, parent_dir: Path, adapters: dict[str, tuple[dict, dict]], merged: bool, bind: str, keep: bool = True
):
    """A store with ``default:1`` from ``parent_dir``, an adapter version per sensor (and its merged full copy when
    ``merged``), and the five hand sensors bound to ``bind``: "adapter", "full" or "parent". With ``keep=False``
    the adapters are fitted into a scratch store and only the merged copies land in ``root`` (the service loads
    every model's latest, so an adapter left there would sit in the parent's bank)."""
    from model_store import ModelStore, SensorRecord

    store = ModelStore(root)
    publish_parent(store, parent_dir)
    scratch = store
    if not keep:
        scratch = ModelStore(root.parent / f"{root.name}-scratch")
        publish_parent(scratch, parent_dir)
    for i, (sensor, (cfg, ten)) in enumerate(adapters.items()):
        validate = i < len(SENSORS)  # the served ones are checked; the rest are copies of the same kinds
        publish_adapter(scratch, sensor, cfg, {k: v.clone() for k, v in ten.items()}, validate=validate)
        if merged:
            publish_merged(scratch, sensor, root.parent / f"ckpt-{root.name}", validate=validate, into=store)
    model_of = {"adapter": "cal-{}", "full": "full-{}", "parent": "default"}[bind]
    for s in SENSORS:
        store.put_sensor(SensorRecord(id=s, model=model_of.format(s)))
    return store


# ---- the hand through the service -----------------------------------------------------------------------------


def serve(store: Path, parent_dir: Path, log: Path, env_extra: dict | None = None) -> Server:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TACTILE_")}
    env.update(TACTILE_DEFAULT_MODEL_DIR=str(parent_dir), TACTILE_SHIPPED_MODELS="{}", TACTILE_LOG_LEVEL="WARNING")
    env.update(env_extra or {})
    port = free_port()
    exe = Path(sys.executable).with_name("tactile-serve")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-c", "from service.cli import main; main()"]
    cmd += ["--port", str(port), "--store", str(store)]
    return Server("tactile-serve", cmd, env, port, "/v2/health/ready", log_path=log)


def hand(server: Server, payloads: list[bytes], rate: float, seconds: float, warmup_s: float) -> dict:
    """Warm up (every sensor's first frames: adapter loads, allocator), then the measured hand stream."""
    import httpx

    ws_streams(server.port, SENSORS, payloads, streams=5, rate_hz=rate, duration_s=warmup_s, hand_socket=True)
    c0, t0 = server.cpu_seconds(), time.perf_counter()
    r = ws_streams(server.port, SENSORS, payloads, streams=5, rate_hz=rate, duration_s=seconds, hand_socket=True)
    wall = time.perf_counter() - t0
    cpu = server.cpu_seconds() - c0
    r["server_cpu_s"] = round(cpu, 2)
    r["server_cpu_cores"] = round(cpu / wall, 2)
    r["cpu_ms_per_answered"] = round(1000 * cpu / max(r["answered"], 1), 3)
    try:
        rss = sum(p.memory_info().rss for p in server.processes())
        r["server_rss_mib"] = round(rss / 2**20, 1)
    except Exception:
        r["server_rss_mib"] = None
    with httpx.Client(base_url=server.base, timeout=10) as c:
        ready = c.get("/v2/health/ready").json()
        r["loaded_versions"] = [f"{m['model']}:{m['version']}" for m in ready.get("models", [])]
        try:
            loaded = c.get("/v1/models/default").json().get("loaded") or []
            r["adapters_on_default"] = loaded[0].get("adapters") if loaded else None
        except Exception:
            r["adapters_on_default"] = None
        met = c.get("/metrics").text
        r["adapter_metrics"] = [ln for ln in met.splitlines() if ln.startswith("tactile_adapter")][:12]
        # Over the whole server life (warm-up included): frames per model run.
        sums = [float(ln.rsplit(" ", 1)[1]) for ln in met.splitlines() if ln.startswith("tactile_batch_size_sum")]
        counts = [float(ln.rsplit(" ", 1)[1]) for ln in met.splitlines() if ln.startswith("tactile_batch_size_count")]
        r["mean_batch_size"] = round(sum(sums) / sum(counts), 2) if sum(counts) else None
    return r


def model_only(
    parent, arch: str, adapters: dict, size: int, repeats: int, threads: int, channels_last: bool = False
) -> dict:
    """ms per mixed batch of five in process (median, interleaved): parent, adapter bank, five merged models.
    ``channels_last``: all three NHWC, as the service serves a CNN by default (``TACTILE_CHANNELS_LAST``)."""
    import copy

    import torch

    from tactile.adapter_bank import AdapterBank
    from tactile.calibration import adapt_model

    torch.set_num_threads(threads)
    layout = torch.channels_last if channels_last else torch.contiguous_format
    parent = copy.deepcopy(parent).to(memory_format=layout).eval()
    bank = AdapterBank(parent, arch)
    merged = []
    for k, (cfg, ten) in adapters.items():
        bank.add(k, cfg, {n: v.clone() for n, v in ten.items()})
        m = adapt_model(copy.deepcopy(parent), arch, cfg, {n: v.clone() for n, v in ten.items()})
        merged.append(m.to(memory_format=layout))
    keys = list(adapters)
    x = torch.rand(len(keys), 1, size, size, generator=torch.Generator().manual_seed(0))
    x = x.contiguous(memory_format=layout)
    fns = [lambda: parent(x), lambda: bank(x, keys), lambda: [m(x[i : i + 1]) for i, m in enumerate(merged)]]
    ts: list[list[float]] = [[] for _ in fns]
    with torch.inference_mode():
        for fn in fns:
            for _ in range(5):
                fn()
        for _ in range(repeats):
            for j, fn in enumerate(fns):
                t0 = time.perf_counter()
                fn()
                ts[j].append(time.perf_counter() - t0)
    med = [float(np.median(t)) * 1e3 for t in ts]
    return {
        "threads": threads,
        "repeats": repeats,
        "channels_last": channels_last,
        "parent_ms": round(med[0], 3),
        "bank_mixed_ms": round(med[1], 3),
        "five_merged_ms": round(med[2], 3),
        "bank_ratio": round(med[1] / med[0], 2),
        "five_merged_ratio": round(med[2] / med[0], 2),
    }


# ---- memory per sensor (a fresh process per point) ------------------------------------------------------------


def memory_worker(mode: str, n: int, store_root: str) -> None:
    import psutil
    import torch

    from model_store import ModelStore
    from tactile.adapter_bank import AdapterBank
    from tactile.calibration import load_version, read_adapter

    torch.set_num_threads(1)
    proc = psutil.Process()
    store = ModelStore(store_root)
    names = [f"tip_{i:03d}" for i in range(n)]
    with torch.inference_mode():
        # The baseline holds the imports, the store and a first model run (allocator, kernels) for both modes.
        warm, warm_meta, _ = load_version(store, "default", "1")
        size = warm_meta.preprocess.size  # the parent's input size (64 px for default, 96 for tactip)
        x = torch.rand(5, 1, size, size)
        warm(x)
        del warm
        base = proc.memory_info().rss
        t0 = time.perf_counter()
        if mode == "bank":
            parent, meta, _ = load_version(store, "default", "1")
            t_parent = time.perf_counter() - t0
            bank = AdapterBank(parent, meta.arch)
            psha = store.resolve("default:1").files["model.safetensors"]
            for s in names:
                cfg, ten = read_adapter(store, f"cal-{s}", "1", psha)
                bank.add(s, cfg, ten)
            load = time.perf_counter() - t0
            bank(x, [names[i % n] for i in range(5)])
            held = sum(bank.nbytes(k) for k in bank.keys())
        else:
            t_parent = None
            models = [load_version(store, f"full-{s}", "1")[0] for s in names]
            load = time.perf_counter() - t0
            for i, m in enumerate(models[:5]):
                m(x[i : i + 1])
            held = sum(sum(t.numel() * t.element_size() for t in m.state_dict().values()) for m in models)
    rss = proc.memory_info().rss
    print(
        json.dumps(
            {
                "mode": mode,
                "sensors": n,
                "rss_base_mib": round(base / 2**20, 1),
                "rss_mib": round(rss / 2**20, 1),
                "rss_growth_mib": round((rss - base) / 2**20, 2),
                "tensor_bytes": held,
                "load_s": round(load, 4),
                "parent_load_s": None if t_parent is None else round(t_parent, 4),
                "load_ms_per_sensor": round(1000 * (load - (t_parent or 0)) / n, 3),
            }
        )
    )


def memory_points(store_root: Path, counts: list[int]) -> list[dict]:
    out = []
    for mode in ("bank", "full"):
        for n in counts:
            r = subprocess.run(
                [sys.executable, __file__, "--memory-worker", mode, str(n), str(store_root)],
                capture_output=True,
                text=True,
                cwd=REPO,
                timeout=600,
            )
            if r.returncode != 0:
                out.append({"mode": mode, "sensors": n, "error": r.stderr.strip().splitlines()[-1:]})
            else:
                out.append(json.loads(r.stdout.strip().splitlines()[-1]))
    return out


# ---- TacViT profile -------------------------------------------------------------------------------------------


def vit_profile(ckpt: Path, threads: int) -> dict:
    """The profile in a fresh process (the bench's own process has run servers' clients and other models)."""
    r = subprocess.run(
        [sys.executable, __file__, "--profile-worker", str(ckpt), str(threads)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=600,
    )
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1:]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def profile_worker(ckpt: str, threads: int, rows: int = 15) -> None:
    import torch
    from torch.profiler import ProfilerActivity, profile

    from tactile.adapter_bank import AdapterBank
    from tactile.checkpoint import load_model, read_manifest

    meta = read_manifest(Path(ckpt) / "manifest.json")
    parent = load_model(Path(ckpt) / "model.safetensors", meta).eval()
    adapters = {s: vit_adapter(parent, 4, seed=i) for i, s in enumerate(SENSORS)}

    torch.set_num_threads(threads)
    bank = AdapterBank(parent, "tacvit")
    for k, (cfg, ten) in adapters.items():
        bank.add(k, cfg, {n: v.clone() for n, v in ten.items()})
    keys = list(adapters)
    x = torch.rand(5, 1, 128, 128)
    with torch.inference_mode():
        for _ in range(3):
            bank(x, keys)
            parent(x)
        t, tp = [], []
        for _ in range(30):  # interleaved: a busy box slows both alike
            t0 = time.perf_counter()
            bank(x, keys)
            t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            parent(x)
            tp.append(time.perf_counter() - t0)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(5):
                bank(x, keys)
    table = []
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    for e in sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:rows]:
        table.append(
            {
                "op": e.key,
                "calls": e.count,
                "self_ms_per_batch": round(e.self_cpu_time_total / 1000 / 5, 2),
                "share": round(e.self_cpu_time_total / max(total, 1), 3),
            }
        )
    res = {
        "threads": threads,
        "bank_batch5_ms": round(float(np.median(t)) * 1e3, 1),
        "parent_batch5_ms": round(float(np.median(tp)) * 1e3, 1),
        "frames_per_s_bank": round(5 / float(np.median(t)), 1),
        "profiled_ms_per_batch": round(total / 1000 / 5, 1),
        "top_ops": table,
    }
    # The rest of a frame's path in the service, in this process: decode, preprocess, the parent's Predictor.
    from service.rig import build_fingertips
    from tactile.frames import decode_frame
    from tactile.predictor import Predictor

    payloads = [f for t in build_fingertips(SENSORS, 4, 0, 5) for f in t.frames]
    pred = Predictor(parent, meta)
    stages: dict[str, list[float]] = {"decode_ms": [], "preprocess_ms": [], "model_b1_ms": [], "model_b5_ms": []}
    for rep in range(3):
        imgs = []
        for f in payloads:
            t0 = time.perf_counter()
            d = decode_frame(f)
            t1 = time.perf_counter()
            imgs.append(pred.preprocess(d))
            t2 = time.perf_counter()
            if rep:
                stages["decode_ms"].append(t1 - t0)
                stages["preprocess_ms"].append(t2 - t1)
        for i in range(0, len(imgs) - 4, 5):
            t0 = time.perf_counter()
            pred.predict_processed(imgs[i : i + 1])
            t1 = time.perf_counter()
            pred.predict_processed(imgs[i : i + 5])
            t2 = time.perf_counter()
            if rep:
                stages["model_b1_ms"].append(t1 - t0)
                stages["model_b5_ms"].append(t2 - t1)
    res["frame_path_in_process"] = {k: round(float(np.median(v)) * 1e3, 2) for k, v in stages.items()}
    print(json.dumps(res))


# ---- printing -------------------------------------------------------------------------------------------------


def print_hand(title: str, rows: dict[str, dict], base: str | None) -> None:
    print(f"\n{title}")
    w = max(34, *(len(n) for n in rows))
    hdr = f"{'configuration':<{w}} {'sent':>5} {'answered':>8} {'dropped':>7} {'lost':>4} {'p50 ms':>7} {'p99 ms':>7}"
    print(hdr + f" {'cpu ms/frame':>12} {'cores':>5} {'batch':>5} {'RSS MiB':>7} {'cost vs (c)':>11}")
    ref = rows[base]["cpu_ms_per_answered"] if base and base in rows and "error" not in rows[base] else None
    for name, r in rows.items():
        if "error" in r:
            print(f"{name:<{w}} ERROR {r['error']}")
            continue
        ratio = f"{r['cpu_ms_per_answered'] / ref:.2f}x" if ref else "-"
        print(
            f"{name:<{w}} {r['sent']:>5} {r['answered']:>8} {r['dropped']:>7} {r['lost']:>4} {r['p50_ms']!s:>7} "
            f"{r['p99_ms']!s:>7} {r['cpu_ms_per_answered']:>12} {r['server_cpu_cores']:>5} {r['mean_batch_size']!s:>5} "
            f"{r['server_rss_mib']!s:>7} {ratio:>11}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=25.0, help="measured hand stream per CNN configuration")
    ap.add_argument("--vit-seconds", type=float, default=20.0, help="measured hand stream for TacViT-Ti")
    ap.add_argument("--warmup", type=float, default=3.0, help="unmeasured stream before each measured one")
    ap.add_argument("--rate", type=float, default=60.0, help="frames per second per fingertip")
    ap.add_argument("--counts", type=int, nargs="+", default=[1, 10, 100], help="sensors per memory point")
    ap.add_argument("--default-model", default=str(REPO / "service" / "default_model"))
    ap.add_argument("--vit-arch", default="tacvit_ti16_128")
    ap.add_argument(
        "--vit-threads",
        type=int,
        nargs="+",
        default=[2, 1],
        help="TACTILE_TORCH_THREADS for the TacViT server (a run each)",
    )
    ap.add_argument(
        "--cnn-kinds",
        nargs=len(SENSORS),
        default=CNN_KINDS,
        metavar="KIND",
        help=f"the hand's {len(SENSORS)} CNN adapters, '+'-joined parts of bn_stats, bn_params, convs (the last one), "
        f"all-convs, lora, head, affine (default: {' '.join(CNN_KINDS)})",
    )
    ap.add_argument("--no-vit", action="store_true")
    ap.add_argument("--json", default=None, help="default: bench/results/adapters_<commit>.json")
    ap.add_argument("--memory-worker", nargs=3, metavar=("MODE", "N", "STORE"), help=argparse.SUPPRESS)
    ap.add_argument("--profile-worker", nargs=2, metavar=("CKPT", "THREADS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.profile_worker:
        profile_worker(args.profile_worker[0], int(args.profile_worker[1]))
        return
    if args.memory_worker:
        memory_worker(args.memory_worker[0], int(args.memory_worker[1]), args.memory_worker[2])
        return

    from tqdm import tqdm

    from service.rig import build_fingertips
    from tactile.checkpoint import load_model, read_manifest

    t_start = time.perf_counter()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO)
    commit = commit.stdout.strip() or "unknown"
    status = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True, cwd=REPO).stdout
    dirty = any(ln and not ln[3:].startswith("bench/results/") for ln in status.splitlines())
    work = Path(tempfile.mkdtemp(prefix="adapters-bench-"))
    parent_dir = Path(args.default_model)
    steps = ["frames", "stores", "hand (a)", "hand (b)", "hand (c)", "model only", "memory"]
    if not args.no_vit:
        steps += ["vit store", "vit hand", "vit profile"]
    bar = tqdm(total=len(steps), desc="adapters bench", unit="step")
    out: dict = {
        "command": " ".join(["python", "bench/adapters.py", *sys.argv[1:]]),
        "commit": commit,
        "working_tree_dirty": dirty,
        "machine": machine_facts(),
        "settings": {k: v for k, v in vars(args).items() if not k.endswith("_worker")},
    }

    def step(name: str) -> None:
        bar.set_postfix_str(name)

    step("frames")
    tips = build_fingertips(SENSORS, 24, 0, 5)
    payloads = [f for t in tips for f in t.frames]
    bar.update()

    # ---- 1. the hand: three stores on the shipped CNN -------------------------------------------------------
    step("stores")
    meta = read_manifest(parent_dir / "manifest.json")
    parent = load_model(parent_dir / "model.safetensors", meta).eval()
    hand_adapters = {s: cnn_adapter(parent, k, seed=i) for i, (s, k) in enumerate(zip(SENSORS, args.cnn_kinds))}
    stores = {}
    for bind in ("adapter", "full", "parent"):
        root = work / f"store-{bind}"
        # (a) holds the adapters, (b) only their merged copies, (c) nothing but the parent.
        adapters = hand_adapters if bind != "parent" else {}
        build_store(root, parent_dir, adapters, merged=bind == "full", bind=bind, keep=bind == "adapter")
        stores[bind] = root
    bar.update()
    configs = {
        "(a) 5 adapters, one backbone": "adapter",
        "(b) 5 merged full models": "full",
        "(c) 1 uncalibrated model": "parent",
    }
    hand_rows: dict[str, dict] = {}
    for label, bind in configs.items():
        step(f"hand {label[:3]}")
        srv = serve(stores[bind], parent_dir, work / f"serve-{bind}.log")
        try:
            srv.start(timeout_s=180)
            r = hand(srv, payloads, args.rate, args.seconds, args.warmup)
            r["ready_s"] = srv.ready_s
            hand_rows[label] = r
        except Exception as e:  # reported, not hidden
            hand_rows[label] = {"error": f"{type(e).__name__}: {e}", "log": str(srv.log_path)}
        finally:
            srv.stop()
        bar.update()
    base = "(c) 1 uncalibrated model"
    for r in hand_rows.values():
        if "error" not in r and "error" not in hand_rows[base]:
            r["cost_vs_uncalibrated"] = round(r["cpu_ms_per_answered"] / hand_rows[base]["cpu_ms_per_answered"], 2)
            r["p50_vs_uncalibrated"] = round(r["p50_ms"] / hand_rows[base]["p50_ms"], 2)
    out["hand_cnn"] = {"model": f"{meta.arch} @ {meta.preprocess.size} px ({args.default_model})", "rows": hand_rows}
    out["hand_cnn"]["adapter_kinds"] = dict(zip(SENSORS, args.cnn_kinds))

    step("model only")
    out["model_only_cnn"] = model_only(parent, meta.arch, hand_adapters, meta.preprocess.size, 300, threads=1)
    out["model_only_cnn_channels_last"] = model_only(
        parent, meta.arch, hand_adapters, meta.preprocess.size, 300, threads=1, channels_last=True
    )
    bar.update()

    # ---- 2. memory and load time per sensor -----------------------------------------------------------------
    step("memory")
    n_max = max(args.counts)
    many = {f"tip_{i:03d}": cnn_adapter(parent, CNN_KINDS[i % len(CNN_KINDS)], seed=100 + i) for i in range(n_max)}
    mem_root = work / "store-memory"
    t0 = time.perf_counter()
    build_store(mem_root, parent_dir, many, merged=True, bind="parent")
    out["memory_store_build_s"] = round(time.perf_counter() - t0, 1)
    out["memory"] = memory_points(mem_root, sorted(args.counts))
    out["memory_model"] = f"{meta.arch} @ {meta.preprocess.size} px, adapter kinds cycling {CNN_KINDS}"
    bar.update()

    # ---- 3. TacViT-Ti at 128 px -----------------------------------------------------------------------------
    if not args.no_vit:
        from bench.common import make_bench_checkpoint

        step("vit store")
        vit_dir = make_bench_checkpoint(work / "vit-ckpt", args.vit_arch, 128)
        vmeta = read_manifest(vit_dir / "manifest.json")
        vparent = load_model(vit_dir / "model.safetensors", vmeta).eval()
        vit_adapters = {s: vit_adapter(vparent, 4, seed=i) for i, s in enumerate(SENSORS)}
        vit_rows: dict[str, dict] = {}
        try:
            build_store(work / "store-vit", vit_dir, vit_adapters, merged=False, bind="adapter")
            vit_bind = "(a) 5 LoRA adapters, one backbone"
        except Exception as e:
            vit_rows["adapter store"] = {"error": f"{type(e).__name__}: {e}"}
            build_store(work / "store-vit", vit_dir, {}, merged=False, bind="parent")
            vit_bind = "(c) 1 uncalibrated model (adapters failed)"
        bar.update()
        step("vit hand")
        for threads in args.vit_threads:
            label = f"{vit_bind}, {threads} torch thread{'s' if threads > 1 else ''}"
            srv = serve(
                work / "store-vit", vit_dir, work / f"serve-vit-{threads}.log", {"TACTILE_TORCH_THREADS": str(threads)}
            )
            try:
                srv.start(timeout_s=300)
                r = hand(srv, payloads, args.rate, args.vit_seconds, args.warmup)
                r["ready_s"] = srv.ready_s
                vit_rows[label] = r
            except Exception as e:
                vit_rows[label] = {"error": f"{type(e).__name__}: {e}", "log": str(srv.log_path)}
            finally:
                srv.stop()
        bar.update()
        step("vit profile")
        out["hand_vit"] = {
            "model": f"{args.vit_arch} @ 128 px (untrained, LoRA merged)",
            "rows": vit_rows,
        }
        out["vit_profile"] = vit_profile(vit_dir, threads=max(args.vit_threads))
        bar.update()
    bar.close()
    out["wall_s"] = round(time.perf_counter() - t_start, 1)

    # ---- tables -----------------------------------------------------------------------------------------------
    m = out["machine"]
    print(
        f"\ncommit {commit}{' (dirty tree)' if dirty else ''}, {m['cpu_model']}, {m['cpus']} CPUs, wall {out['wall_s']} s"
    )
    print_hand(
        f"1. hand of five at {args.rate:g} Hz each, {args.seconds:g} s, {out['hand_cnn']['model']}", hand_rows, base
    )
    for key in ("model_only_cnn", "model_only_cnn_channels_last"):
        mo = out[key]
        print(
            f"   model only, mixed batch of 5, {mo['threads']} thread, {'NHWC' if mo['channels_last'] else 'NCHW'}: "
            f"parent {mo['parent_ms']} ms, adapter bank {mo['bank_mixed_ms']} ms ({mo['bank_ratio']}x), five merged "
            f"models {mo['five_merged_ms']} ms ({mo['five_merged_ratio']}x)"
        )
    print(f"\n2. memory and load time per sensor ({out['memory_model']}), a fresh process per row")
    print(
        f"{'mode':<22} {'sensors':>7} {'RSS MiB':>8} {'growth MiB':>10} {'KiB/sensor':>10} {'load s':>8} {'ms/sensor':>9}"
    )
    for r in out["memory"]:
        mode = "adapters on 1 bank" if r["mode"] == "bank" else "merged full copies"
        if "error" in r:
            print(f"{mode:<22} {r['sensors']:>7} ERROR {r['error']}")
            continue
        per = 1024 * r["rss_growth_mib"] / r["sensors"]
        print(
            f"{mode:<22} {r['sensors']:>7} {r['rss_mib']:>8} {r['rss_growth_mib']:>10} {per:>10.1f} "
            f"{r['load_s']:>8} {r['load_ms_per_sensor']:>9}"
        )
    if not args.no_vit:
        print_hand(
            f"\n3. {out['hand_vit']['model']}, hand of five at {args.rate:g} Hz, {args.vit_seconds:g} s",
            out["hand_vit"]["rows"],
            None,
        )
        vp = out["vit_profile"]
        if "error" in vp:
            print(f"   profile ERROR {vp['error']}")
            vp = {
                "threads": None,
                "bank_batch5_ms": None,
                "frames_per_s_bank": None,
                "parent_batch5_ms": None,
                "top_ops": [],
            }
        print(
            f"   in process, batch of 5, {vp['threads']} threads: adapter bank {vp['bank_batch5_ms']} ms "
            f"({vp['frames_per_s_bank']} frames/s), parent alone {vp['parent_batch5_ms']} ms; top ops (self CPU):"
        )
        fp = vp.get("frame_path_in_process") or {}
        print(
            f"   one frame's path in process (parent Predictor, median ms): decode {fp.get('decode_ms')}, "
            f"preprocess {fp.get('preprocess_ms')}, model batch 1 {fp.get('model_b1_ms')}, batch 5 {fp.get('model_b5_ms')}"
        )
        for o in vp["top_ops"][:10]:
            print(f"     {o['op']:<40} {o['calls']:>6} calls {o['self_ms_per_batch']:>8} ms/batch {o['share']:>6.1%}")
    path = Path(args.json) if args.json else REPO / "bench" / "results" / f"adapters_{commit}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
