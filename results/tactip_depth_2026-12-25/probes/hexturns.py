"""Measurement probe (2026-12-25): ``scripts/build_tactip_model.py`` with every training frame also read turned by
multiples of STEP degrees about the skin's centre (60: the symmetry of the hexagonal 331-pin lattice), the tilt
turned to match (``tactile.targets.turn_in_plane``), one view drawn per item per epoch. The views replace the
training's ``--max-rotate`` ones, so pass ``--max-rotate 10`` to switch them on.

    python results/tactip_depth_2026-12-25/probes/hexturns.py 60 -- --max-rotate 10 BUILD_ARGS...
"""

import runpy
import sys
from pathlib import Path

import tactile.dataset as dataset

BUILD = Path(__file__).resolve().parents[3] / "scripts" / "build_tactip_model.py"


def main() -> None:
    step = float(sys.argv[1])

    def lattice_turns(max_deg, views):
        k = int(round(180 / step))
        return tuple(float(step * i) for i in range(-k, k + 1)) if max_deg else (0.0,)

    dataset.turn_angles = lattice_turns
    print("views", lattice_turns(10, 5), flush=True)
    sys.argv = [str(BUILD), *sys.argv[3:]]
    runpy.run_path(str(BUILD), run_name="__main__")


if __name__ == "__main__":
    main()
