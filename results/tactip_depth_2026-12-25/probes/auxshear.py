"""Measurement probe (2026-12-25): ``scripts/build_tactip_model.py`` trained on more of the folders' labels
(e.g. the shear slid before each frame) beside z, Rx, Ry; the held-back MAE is printed for every target.

    python results/tactip_depth_2026-12-25/probes/auxshear.py z,Rx,Ry,shear_x,shear_y -- BUILD_ARGS...
"""

import runpy
import sys
from pathlib import Path

import tactile.dataset as dataset

BUILD = Path(__file__).resolve().parents[3] / "scripts" / "build_tactip_model.py"


def main() -> None:
    names = tuple(sys.argv[1].split(","))
    read = dataset.read_sensor_folder

    def read_with(root, targets=dataset.DEFAULT_TARGET_NAMES, size=128, limit=None):
        return read(root, targets=names, size=size, limit=limit)

    dataset.read_sensor_folder = read_with
    sys.argv = [str(BUILD), *sys.argv[3:]]
    runpy.run_path(str(BUILD), run_name="__main__")


if __name__ == "__main__":
    main()
