"""Per-frame trust on the shipped default model: simulated frames of its own fingertips vs four bad frames, and
what the trust fields cost per model call.

    python bench/trust_check.py [--repeats 200]

Scores: frames of the simulated hand (sim_tip_0..4, the contact loop tactile-rig sends and random contact poses)
and black / white / uniform-noise / phone-like frames (tests.support.bad_frames), through the sensor's
preprocessing, Predictor.serve_processed and tactile.trust.assess — what every transport runs.

Cost: the model call the batcher made before (Predictor.predict_processed) against the one it makes now
(serve_processed: targets and embedding distance in one call), and that plus assess and to_dict (what
service.inference adds per request), in process, one torch thread and channels-last as the service runs it,
alternating the variants so that load on the machine hits them alike.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

# The shared test helpers (tiny checkpoints, synthetic frames) live in tests/support.py, importable from the repo root.
if str(Path(__file__).resolve().parents[1]) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=200, help="timed calls per variant and batch size")
    ap.add_argument("--batch-sizes", default="1,5,32")
    args = ap.parse_args()

    import torch

    from service.rig import contact_loop
    from tactile.frames import decode_frame
    from tactile.predictor import Predictor
    from tactile.sim import hand_fingertips, render_frames, sample_poses
    from tactile.trust import assess
    from tests.support import bad_frames

    torch.set_num_threads(1)
    d = REPO / "service" / "default_model"
    p = Predictor.from_files(d / "model.safetensors", d / "manifest.json", channels_last=True)
    med, shifted_at, far_at = p.frame_levels()
    print(f"default model: held-out median distance {med:.4f}; shifted above {shifted_at:.3f}, far above {far_at:.3f}")

    def trust_of(images):
        x = np.stack([p.preprocess(im) for im in images])
        out = p.serve_processed(x)
        t = len(p.target_names)
        return assess(p, x, out[:, :t], out[:, t])

    rows = []
    for tip in hand_fingertips(5, 0):
        for kind, poses, seed in (
            ("loop", contact_loop(64, phase=0.3), 123),
            ("random", sample_poses(np.random.default_rng(5), 64), 7),
        ):
            trust = trust_of(render_frames(tip, poses, rng=seed))
            scores = np.array([t.ood_score for t in trust])
            levels = {lv: sum(t.ood_level == lv for t in trust) for lv in ("in-distribution", "shifted", "far")}
            rows.append(
                {
                    "frames": f"{tip.id} {kind}",
                    "n": len(trust),
                    "median": float(np.median(scores)),
                    "max": float(scores.max()),
                    "levels": levels,
                    "out_of_range": sum(bool(t.out_of_range) for t in trust),
                }
            )
    for name, png in bad_frames().items():
        t = trust_of([decode_frame(png)])[0]
        rows.append(
            {
                "frames": name,
                "n": 1,
                "median": t.ood_score,
                "max": t.ood_score,
                "levels": {t.ood_level: 1},
                "white_fraction_z": t.white_fraction_z,
                "out_of_range": t.out_of_range,
                "contact": t.contact,
            }
        )
    for r in rows:
        print(json.dumps(r))

    frames = render_frames(hand_fingertips(5, 0)[0], sample_poses(np.random.default_rng(9), 32), rng=9)
    x = np.stack([p.preprocess(im) for im in frames])
    t = len(p.target_names)

    def before(b):
        p.predict_processed(x[:b])

    def model_call(b):
        p.serve_processed(x[:b])

    def after(b):
        out = p.serve_processed(x[:b])
        [f.to_dict() for f in assess(p, x[:b], out[:, :t], out[:, t])]

    def two_calls(b):  # the embedding by a second model call, for comparison
        p.predict_processed(x[:b])
        p.embed_processed(x[:b])

    variants = (("before", before), ("serve_processed", model_call), ("after", after), ("two_calls", two_calls))
    for b in [int(v) for v in args.batch_sizes.split(",")]:
        for _, fn in variants:
            for _ in range(10):
                fn(b)  # warm
        times = {name: [] for name, _ in variants}
        for _ in range(args.repeats):
            for name, fn in variants:
                t0 = time.perf_counter()
                fn(b)
                times[name].append(time.perf_counter() - t0)
        ms = {k: float(np.median(v)) * 1000 for k, v in times.items()}
        print(
            f"batch {b:3d} (median of {args.repeats}): before {ms['before']:.3f} ms; serve_processed {ms['serve_processed']:.3f} ms; "
            f"after (+ assess, to_dict) {ms['after']:.3f} ms, x{ms['after'] / ms['before']:.2f}; "
            f"two model calls {ms['two_calls']:.3f} ms"
        )


if __name__ == "__main__":
    main()
