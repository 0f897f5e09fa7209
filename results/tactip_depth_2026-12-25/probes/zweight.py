"""Measurement probe (2026-12-25): ``scripts/build_tactip_model.py`` with per-target weights on the L1 loss, and the
early-stopping score weighted the same way. The trainer has no such option; this patches its loss for one run.

    python results/tactip_depth_2026-12-25/probes/zweight.py W_Z W_RX W_RY -- BUILD_ARGS...
"""

import runpy
import sys
from pathlib import Path

import numpy as np
import torch

import training.trainer as trainer

BUILD = Path(__file__).resolve().parents[3] / "scripts" / "build_tactip_model.py"


def main() -> None:
    weights = [float(v) for v in sys.argv[1:4]]
    loss, score = trainer.masked_loss, trainer._validate

    def weighted_loss(pred, y, mask, kind="mse"):
        return loss(pred, y, mask * torch.tensor(weights, dtype=mask.dtype, device=mask.device), kind)

    def weighted_validate(model, dataset, precision, device):
        mae_norm, _ = score(model, dataset, precision, device=device)
        w = np.array(weights)
        names = dataset.spec.names
        val_mae = {n: float(mae_norm[j] * dataset.spec.scale()[j]) for j, n in enumerate(names)}
        return float((mae_norm * w).sum() / w.sum()), val_mae

    trainer.masked_loss, trainer.validate = weighted_loss, weighted_validate
    sys.argv = [str(BUILD), *sys.argv[5:]]
    runpy.run_path(str(BUILD), run_name="__main__")


if __name__ == "__main__":
    main()
