"""Measurement probe (2026-12-25): ``scripts/build_tactip_model.py`` on a seeded fraction of cr_tactip's training
frames; the validation and the 600 held-back test frames are those of the full build.

    python results/tactip_depth_2026-12-25/probes/subtrain.py FRACTION -- BUILD_ARGS...
"""

import runpy
import sys
from pathlib import Path

import numpy as np

import training.experiments.splits as splits

BUILD = Path(__file__).resolve().parents[3] / "scripts" / "build_tactip_model.py"


def main() -> None:
    fraction = float(sys.argv[1])
    split = splits.sensor_split

    def fewer(n, sensor_id, seed, test_fraction, val_fraction):
        s = split(n, sensor_id, seed, test_fraction, val_fraction)
        k = int(round(fraction * len(s.train)))
        keep = np.sort(np.random.default_rng(1234).permutation(len(s.train))[:k])
        print(f"train frames {k} of {len(s.train)}", flush=True)
        return splits.SensorSplit(train=s.train[keep], val=s.val, test=s.test)

    splits.sensor_split = fewer
    sys.argv = [str(BUILD), *sys.argv[3:]]
    runpy.run_path(str(BUILD), run_name="__main__")


if __name__ == "__main__":
    main()
