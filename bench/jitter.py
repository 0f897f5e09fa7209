"""The machine's latency floor: how long this box takes the CPU away from a running process, and what that alone
does to a frame stream's p99 before any model runs.

    python bench/jitter.py [--seconds 8] [--rig-s 10] [--json bench/results/jitter.json]

1. **CPU gaps.** One process per CPU, pinned, spins reading the clock; any step between two reads longer than
   2 ms is time the process was not running (the hypervisor or another task had the core). Both CPUs are measured
   at once, so a gap seen on both at the same moment is the whole machine pausing. ``steal`` is what the kernel
   itself counts as stolen by the hypervisor over the same window (``/proc/stat``).
2. **Implied floor.** A frame that arrives inside a gap waits for the rest of it. For frames arriving uniformly,
   the fraction delayed by more than ``--deadline-ms`` is ``sum(max(0, gap - deadline)) / time`` and the p99 of
   that wait follows from the same gaps; this is a lower bound for any server whose work runs on one of these
   CPUs (every latency adds to it).
3. **Echo rig.** ``bench/echo_server.py`` answers each frame at once without decoding it; the rig client of
   ``bench/run.py`` (5 fingertips at 60 Hz on one hand socket) drives it. Its p99 is the floor of the machine plus
   the transport plus the client, measured, not modelled.

``bench/run.py`` runs the same measurement before its servers and prints it above the table.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import free_port, wait_port, ws_streams  # noqa: E402

GAP_S = 0.002  # a step longer than this between two clock reads of a spinning loop is a gap


def _steal_jiffies() -> int | None:
    try:
        fields = open("/proc/stat").readline().split()
        return int(fields[8])  # cpu  user nice system idle iowait irq softirq steal ...
    except (OSError, IndexError, ValueError):
        return None


def _spin(cpu: int | None, seconds: float, out) -> None:
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    gaps = []
    clock = time.monotonic
    end = clock() + seconds
    last = clock()
    while last < end:
        now = clock()
        if now - last > GAP_S:
            gaps.append((last, now))
        last = now
    out.put((cpu, gaps))


def cpu_gaps(seconds: float) -> dict:
    """Spin on every CPU at once for ``seconds``; per CPU the gaps (start, end) in monotonic seconds."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    steal0 = _steal_jiffies()
    procs = [ctx.Process(target=_spin, args=(c, seconds, q), daemon=True) for c in cpus]
    for p in procs:
        p.start()
    got = dict(q.get(timeout=seconds + 60) for _ in procs)
    for p in procs:
        p.join(10)
    steal1 = _steal_jiffies()
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    steal_s = (steal1 - steal0) / hz if steal0 is not None and steal1 is not None else None
    return {"seconds": seconds, "gaps": {str(c): g for c, g in got.items()}, "steal_s": steal_s}


def floor_fraction(gaps_s: list[float], seconds: float, deadline_s: float) -> float:
    """Fraction of uniformly arriving frames that wait longer than ``deadline_s`` for the CPU to come back."""
    return sum(max(0.0, g - deadline_s) for g in gaps_s) / seconds


def floor_percentile(gaps_s: list[float], seconds: float, q: float = 99.0) -> float:
    """The ``q``-th percentile (seconds) of the wait a uniformly arriving frame has for the CPU to come back."""
    tail = 1.0 - q / 100.0
    if floor_fraction(gaps_s, seconds, 0.0) <= tail:
        return 0.0
    lo, hi = 0.0, max(gaps_s)
    for _ in range(60):  # the fraction falls monotonically with the deadline: bisect
        mid = (lo + hi) / 2
        if floor_fraction(gaps_s, seconds, mid) > tail:
            lo = mid
        else:
            hi = mid
    return hi


def summarise_gaps(raw: dict, deadline_ms: float) -> dict:
    per_cpu = {}
    spans = {}
    for cpu, gaps in sorted(raw["gaps"].items(), key=lambda kv: kv[0]):
        d = [b - a for a, b in gaps]
        spans[cpu] = [(a, b) for a, b in gaps if b - a > 0.02]
        per_cpu[cpu] = {
            "gaps_over_2ms": len(d),
            "gaps_over_20ms": sum(x > 0.02 for x in d),
            "max_gap_ms": round(max(d) * 1000, 1) if d else 0.0,
            "time_lost_pct": round(100 * sum(d) / raw["seconds"], 2),
            "frames_over_deadline_pct": round(100 * floor_fraction(d, raw["seconds"], deadline_ms / 1000), 3),
            "implied_p99_ms": round(1000 * floor_percentile(d, raw["seconds"]), 1) if d else 0.0,
        }
    both = None
    if len(spans) == 2:
        a, b = spans.values()
        both = sum(1 for x in a if any(min(x[1], y[1]) - max(x[0], y[0]) > 0.005 for y in b))
    return {
        "seconds": raw["seconds"],
        "steal_s": raw["steal_s"],
        "deadline_ms": deadline_ms,
        "per_cpu": per_cpu,
        "long_gaps_on_all_cpus_at_once": both,
    }


def echo_rig(rig_s: float, payloads: list[bytes], sensors: list[str]) -> dict:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "bench" / "echo_server.py"), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_port(port, 30)
        return ws_streams(
            port, sensors, payloads, streams=len(sensors), rate_hz=60.0, duration_s=rig_s, hand_socket=True
        )
    finally:
        proc.terminate()
        proc.wait(10)


def measure(
    seconds: float = 8.0, rig_s: float = 10.0, deadline_ms: float = 20.0, payloads: list[bytes] | None = None
) -> dict:
    """The whole floor: CPU gaps (and what they imply) and the echo rig; what ``bench/run.py`` records."""
    from bench.common import bench_frames

    gaps = summarise_gaps(cpu_gaps(seconds), deadline_ms)
    if payloads is None:
        payloads, _ = bench_frames(64)
    rig = echo_rig(rig_s, payloads, [f"sim_tip_{i}" for i in range(5)])
    keep = ("sent", "answered", "dropped", "lost", "p50_ms", "p99_ms", "max_ms", "late_sends", "errors")
    return {"cpu_gaps": gaps, "echo_rig_5x60Hz": {k: rig.get(k) for k in keep}}


def describe(floor: dict) -> str:
    g = floor["cpu_gaps"]
    lines = [f"noise floor ({g['seconds']} s spinning on every CPU at once; hypervisor steal {g['steal_s']} s):"]
    for cpu, s in g["per_cpu"].items():
        lines.append(
            f"  CPU {cpu}: {s['gaps_over_2ms']} gaps > 2 ms, {s['gaps_over_20ms']} > 20 ms, longest {s['max_gap_ms']} ms, "
            f"{s['time_lost_pct']} % of the time lost; frames that would wait > {g['deadline_ms']:g} ms: "
            f"{s['frames_over_deadline_pct']} %, implied p99 {s['implied_p99_ms']} ms"
        )
    if g["long_gaps_on_all_cpus_at_once"] is not None:
        lines.append(f"  gaps > 20 ms on both CPUs at the same moment: {g['long_gaps_on_all_cpus_at_once']}")
    e = floor["echo_rig_5x60Hz"]
    lines.append(
        f"  echo server (no work) under the 5 x 60 Hz rig: {e['answered']}/{e['sent']} answered, "
        f"p50 {e['p50_ms']} / p99 {e['p99_ms']} / max {e['max_ms']} ms"
    )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=8.0, help="how long every CPU spins")
    ap.add_argument("--rig-s", type=float, default=10.0, help="how long the rig drives the echo server")
    ap.add_argument("--deadline-ms", type=float, default=20.0, help="the latency budget the floor is judged against")
    ap.add_argument("--json", help="write the result here")
    args = ap.parse_args()
    if args.seconds <= 0 or args.rig_s <= 0 or args.deadline_ms <= 0:
        ap.error("--seconds, --rig-s and --deadline-ms must be positive")
    floor = measure(args.seconds, args.rig_s, args.deadline_ms)
    print(describe(floor))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(floor, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
