"""The Bristol group's baseline CNN for TacTip pose/force regression.

Four conv blocks of 32 filters (kernels 11, 9, 7, 5, 'same' padding), each conv -> batch norm -> ReLU ->
2x2 max-pool, then two 512-unit fully connected layers with ReLU (optional dropout) and a linear layer to
the targets. At 128x128 input the conv stack ends at 32 x 8 x 8.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from tactile.models import register_model

KERNELS = (11, 9, 7, 5)
POOLS = ("max", "blurmax")


class BlurMaxPool2d(nn.Module):
    """Anti-aliased 2x down-sampling (Zhang 2019, "Making convolutional networks shift-invariant again"): the max
    over 2x2 windows at stride 1, then a [1 2 1] x [1 2 1] / 16 blur taken at stride 2. A plain stride-2 max-pool
    lets a 1-px shift of the pins change which pixel wins, so the output jumps with the shift; blurring before the
    subsampling keeps it close. Not an ``nn.Conv2d`` (the calibration and the adapter bank adapt those), and the
    blur is a fixed, non-persistent buffer, so checkpoints hold exactly what a max-pool network holds."""

    def __init__(self, channels: int):
        super().__init__()
        k = torch.tensor([1.0, 2.0, 1.0])
        k = torch.outer(k, k) / 16.0
        self.register_buffer("blur", k.expand(channels, 1, 3, 3).contiguous(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            x = F.max_pool2d(x, 2, stride=1)  # H -> H - 1
        else:  # the same maxima, ~3.5x faster than a stride-1 max_pool2d on CPU (its backward is slower: training)
            x = torch.maximum(x[..., :-1, :], x[..., 1:, :])
            x = torch.maximum(x[..., :-1], x[..., 1:])
        x = F.pad(x, (1, 1, 1, 1), mode="reflect")  # H + 1, so the stride-2 blur gives H / 2 as a max-pool does
        return F.conv2d(x, self.blur.to(x.dtype), stride=2, groups=x.shape[1])


def _pool(kind: str, channels: int) -> nn.Module:
    if kind == "max":
        return nn.MaxPool2d(2)
    if kind == "blurmax":
        return BlurMaxPool2d(channels)
    raise ValueError(f"pool must be one of {', '.join(POOLS)}, not {kind!r}")


class SimpleCNN(nn.Module):
    def __init__(
        self,
        num_targets: int = 6,
        image_size: int = 128,
        filters: int = 32,
        kernels: tuple[int, ...] | list[int] = KERNELS,
        fc_units: int = 512,
        dropout: float = 0.0,
        pool: str = "max",
    ):
        super().__init__()
        kernels = tuple(int(k) for k in kernels)
        reduction = 2 ** len(kernels)
        if image_size % reduction:
            raise ValueError(f"simple_cnn needs an image size divisible by {reduction}, got {image_size}")
        self.num_targets = int(num_targets)
        self.config = {
            "num_targets": int(num_targets),
            "image_size": int(image_size),
            "filters": int(filters),
            "kernels": list(kernels),
            "fc_units": int(fc_units),
            "dropout": float(dropout),
        }
        if pool != "max":  # only recorded when it differs, so max-pool checkpoints keep the config they always had
            self.config["pool"] = str(pool)
        blocks: list[nn.Module] = []
        c_in = 1
        for k in kernels:
            blocks += [
                nn.Conv2d(c_in, filters, k, padding="same", bias=False),  # bias is redundant before batch norm
                nn.BatchNorm2d(filters),
                nn.ReLU(inplace=True),
                _pool(pool, filters),
            ]
            c_in = filters
        self.conv = nn.Sequential(*blocks)
        side = image_size // reduction
        self.fc = nn.Sequential(
            nn.Flatten(),
            nn.Linear(filters * side * side, fc_units),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(fc_units, fc_units),
            nn.ReLU(inplace=True),
        )
        self.fc_dropout = nn.Dropout(dropout)
        self.out = nn.Linear(fc_units, num_targets)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The last FC layer's activations, before dropout: what the output layer reads."""
        return self.fc(self.conv(x))

    def head_from_features(self, f: torch.Tensor) -> torch.Tensor:
        """The output layer on :meth:`features` (so a caller that needs both runs the convolutions once)."""
        return self.out(self.fc_dropout(f))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head_from_features(self.features(x))

    def param_group(self, group: str) -> list[str]:
        """Parameter names of an unfreezing group: ``head`` (the FC layers) or ``all``."""
        names = [n for n, _ in self.named_parameters()]
        if group == "head":
            return [n for n in names if n.startswith(("fc.", "out."))]
        if group == "all":
            return names
        raise ValueError(f"simple_cnn has unfreezing groups 'head' and 'all', not {group!r}")


@register_model(
    "simple_cnn",
    description="Bristol baseline CNN: 4x conv32 (k 11/9/7/5) + BN + ReLU + pool, 2x FC512, 128 px grey",
    default_size=128,
)
def simple_cnn(
    num_targets: int = 6,
    image_size: int = 128,
    filters: int = 32,
    kernels: tuple[int, ...] | list[int] = KERNELS,
    fc_units: int = 512,
    dropout: float = 0.0,
    pool: str = "max",
) -> SimpleCNN:
    return SimpleCNN(num_targets, image_size, filters, kernels, fc_units, dropout, pool)


# The serving CNN: the same blocks at half the width with smaller kernels, sized for a hand rig on 2 CPU cores.
# At 64 px the Bristol CNN costs ~0.23 GFLOP a frame, 80% of it in the 9x9 conv on 32 channels; this one costs
# ~0.02. Measured on 2026-12-14, when it was added (cb074a8; one thread, channels-last, batch 5): 2.5 ms a batch
# against 12.3 ms.
LITE_KERNELS = (7, 5, 5, 3)


@register_model(
    "simple_cnn_lite",
    description="serving CNN: 4x conv16 (k 7/5/5/3) + BN + ReLU + pool, 2x FC256, 64 px grey (~10x cheaper)",
    default_size=64,
)
def simple_cnn_lite(
    num_targets: int = 6,
    image_size: int = 64,
    filters: int = 16,
    kernels: tuple[int, ...] | list[int] = LITE_KERNELS,
    fc_units: int = 256,
    dropout: float = 0.0,
    pool: str = "max",
) -> SimpleCNN:
    return SimpleCNN(num_targets, image_size, filters, kernels, fc_units, dropout, pool)
