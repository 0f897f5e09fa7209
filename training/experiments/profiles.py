"""Experiment profiles: how big each part of the study is, and why.

A profile is a typed, frozen description of one whole study: the simulated hand's size, the real data
used, the held-back splits, the model families with their architecture and training settings, and the
tactile pretraining. ``smoke`` is for the test suite, ``cpu`` is the committed run on the 2-core
development machine, ``paper`` is the paper's setting for a GPU machine.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

# Protocol names, as the paper writes them.
TR1_TE1 = "Tr1-Te1"  # train on one fingertip, test on its held-back frames
TR5_TE1 = "Tr5-Te1"  # train on all five, test on each
TR4_TEU = "Tr4-TeU"  # train on four, test on the unseen fifth
SIM_PROTOCOLS = (TR1_TE1, TR5_TE1, TR4_TEU)
REAL_OWN = "real Tr1-Te1"  # a real sensor alone, tested on its own held-back split
REAL_CROSS = "real Tr1-TeU"  # trained on one real sensor, tested on the other one (the real unseen-sensor case)
REAL_PROTOCOLS = (REAL_OWN, REAL_CROSS)
ALL_PROTOCOLS = SIM_PROTOCOLS + REAL_PROTOCOLS
REAL_SENSORS = ("franka_tactip_1", "cr_tactip")


@dataclass(frozen=True)
class SimData:
    sensors: int = 5  # the paper's hand has five fingertips
    per_sensor: int = 400  # labelled frames per fingertip
    seed: int = 0


@dataclass(frozen=True)
class RealData:
    sensors: tuple[str, ...] = REAL_SENSORS
    limit: int | None = None  # first N frames of each sensor (the sets are in random pose order)


@dataclass(frozen=True)
class Splits:
    test_fraction: float = 0.25  # of each sensor's frames: never trained on, the same in every protocol
    val_fraction: float = 0.1  # of the rest: early stopping


@dataclass(frozen=True)
class Family:
    """One model family of the comparison."""

    key: str  # short id used in run ids and file names
    label: str  # shown in tables
    arch: str  # registered architecture
    config: dict = field(default_factory=dict)  # create_model overrides
    train: dict = field(default_factory=dict)  # TrainConfig overrides
    # Encoder initialisation: None = from scratch, "tactile" = this profile's tactile (MAE) pretraining,
    # "simsup" = this profile's supervised pretraining on random simulated fingertips,
    # "imagenet" = the --pretrained snapshot given on the command line.
    init: str | None = None
    protocols: tuple[str, ...] = ALL_PROTOCOLS
    role: str = "vit"  # "cnn" = the baseline the TacViT/CNN ratios divide by
    size: int | None = None  # model input side; None = the profile's

    @property
    def init_key(self) -> str | None:
        """The key of this family's starting point among a study's initialisations: a supervised sim pretraining
        is each family's own (its architecture), the others are shared."""
        return f"simsup:{self.key}" if self.init == "simsup" else self.init


@dataclass(frozen=True)
class Pretrain:
    sim_fingertips: int = 200
    frames_per_fingertip: int = 30
    use_real: bool = True  # real sensors' train+val frames, unlabelled (their test split is excluded)
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    mask_ratio: float = 0.75
    norm_pix_loss: bool = True  # see training.pretrain.PretrainConfig


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    size: int  # model input side in pixels, for every family
    sim: SimData
    real: RealData
    splits: Splits
    families: tuple[Family, ...]
    pretrain: Pretrain | None = None
    # Supervised pretraining on many random simulated fingertips, for families with init="simsup"
    # (training/sim_pretrain.py); only sim_fingertips, frames_per_fingertip, epochs, batch_size and lr are read.
    sim_pretrain: Pretrain | None = None
    seed: int = 0
    device: str = "auto"  # "auto" = cuda when available
    plot_max_points: int = 3000  # scatter plots subsample beyond this many frames
    plot_dpi: int = 110

    def family(self, key: str) -> Family:
        for f in self.families:
            if f.key == key:
                return f
        raise KeyError(f"profile {self.name!r} has no family {key!r}; it has {[f.key for f in self.families]}")

    def size_of(self, family: Family) -> int:
        return family.size or self.size

    @property
    def baseline(self) -> Family:
        return next(f for f in self.families if f.role == "cnn")


# The CPU TacViT encoder: ViT-Ti width (192, 3 heads) at half its depth, patch 8 at 64 px (64 tokens).
# Measured here (idle, batch 32, fwd+bwd): ViT-Ti/8 12 layers 72 img/s, 6 layers 135 img/s,
# ViT-Ti/16 12 layers 116 img/s (but only 16 tokens at 64 px), 6 layers at 96 px 53 img/s.
# Patch 8 keeps ~8 pins per patch row at 64 px; 6 layers halves the cost for little loss at this data size.
CPU_VIT = {
    "image_size": 64,
    "patch_size": 8,
    "hidden_size": 192,
    "num_layers": 6,
    "num_heads": 3,
    "intermediate_size": 768,
    # Full fine-tuning, no LoRA: adapters help when a big pretrained encoder must stay put; a 2.7M-parameter
    # encoder trained from scratch or from our own MAE weights is cheap to train whole, and trains better so.
    "lora_r": 0,
    # Mean of the patch tokens: from scratch on ~700 frames the CLS read-out sat at the constant predictor for
    # 6 epochs (Tr4 fold sim_tip_0, measured on 2026-12-13 when pooling was added, 32ae73c); mean pooling left that
    # plateau after 2.
    "pooling": "mean",
}

# How the CPU TacViT trains. Measured on the Tr4-TeU fold sim_tip_0 (676 frames): the first study's 5 epochs at
# 3e-4 (plateau schedule) ended at the constant predictor (val score 0.33, constant 0.36); 30 epochs at 1e-3 with
# cosine annealing reached 0.306 at epoch 10 and then only fitted the training set; 20 epochs with a 2-epoch
# warm-up, gradient clipping, weight decay 0.05 and mean pooling reached 0.301. The CNN reaches 0.12 in 5.
CPU_VIT_TRAIN = {
    "epochs": 20,
    "batch_size": 32,
    "lr": 1e-3,
    "lr_schedule": "cosine",
    "warmup_epochs": 2,
    "grad_clip": 1.0,
    "weight_decay": 0.05,
    "patience": 20,
    "max_shift": 2,
}
# The CNN: 10 epochs, cosine (its validation score was still falling at epoch 5 in the first study), the same
# shift augmentation (pins move across fingertips' slightly different optics).
CPU_CNN_TRAIN = {"epochs": 10, "batch_size": 32, "lr_schedule": "cosine", "patience": 10, "max_shift": 2}

SMOKE = Profile(
    name="smoke",
    description="the test suite's end-to-end check: tiny data and models, 1 epoch; the numbers mean nothing",
    size=32,
    sim=SimData(sensors=5, per_sensor=40, seed=0),
    real=RealData(limit=24),
    splits=Splits(test_fraction=0.25, val_fraction=0.15),
    families=(
        Family(
            "cnn",
            "CNN",
            "simple_cnn",
            {"image_size": 32, "filters": 4, "fc_units": 16},
            {"epochs": 1, "batch_size": 16},
            role="cnn",
        ),
        Family("tacvit", "TacViT", "tacvit_test", {"image_size": 32}, {"epochs": 1, "batch_size": 16}),
        Family(
            "tacvit_pt",
            "TacViT (tactile-pretrained)",
            "tacvit_test",
            {"image_size": 32},
            {"epochs": 1, "batch_size": 16},
            init="tactile",
            protocols=(TR4_TEU, REAL_CROSS),
        ),
    ),
    pretrain=Pretrain(sim_fingertips=4, frames_per_fingertip=6, epochs=1, batch_size=16),
    plot_dpi=40,  # the figures are only checked to exist; rendering them is most of a smoke run's time
)

# TacViT priors without ImageNet weights, each measured on the cpu profile's own data, splits and seed (so its
# CNN and patch-stem TacViT runs are the cpu study's) on the questions that matter: the unseen simulated fingertip
# (Tr4-TeU) and the unseen real sensor (real Tr1-TeU, trained on cr_tactip, tested on franka_tactip_1).
# The read-out: "mean" (the cpu profile's) against "flatten" (every token, in grid order; see tactile/models/tacvit.py).
CPU_VIT_FLAT = {**CPU_VIT, "pooling": "flatten"}
# The stem: a stack of stride-2 3x3 convolutions to the same 8x8 grid instead of one 8x8 patch projection.
CPU_VIT_CONV = {**CPU_VIT, "stem": "conv"}
CPU_VIT_CONV_FLAT = {**CPU_VIT, "stem": "conv", "pooling": "flatten"}
CPU = Profile(
    name="cpu",
    description="the committed run on the 2-core development machine: the CNN and the ablation's TacViT recipe",
    size=64,
    # 5 x 250 frames: 187 test-free frames per fingertip (169 train + 18 val); Tr4 trains on ~675.
    # Measured here with --threads 1 while other jobs held the cores: the CPU TacViT trains at 50-80 img/s,
    # MAE pretraining at ~90-180 img/s (2 threads: 10-14 img/s, OpenMP barriers starve under contention;
    # idle 2 threads: 135 img/s), and the CNN at 64 px at only 20-35 img/s (its 9x9 conv on 32x32x32 dominates).
    sim=SimData(sensors=5, per_sensor=250, seed=0),
    # 500 of each real sensor's 3000 frames (337 train, 38 val, 125 test).
    real=RealData(limit=500),
    splits=Splits(test_fraction=0.25, val_fraction=0.1),
    families=(
        Family("cnn", "CNN", "simple_cnn", {"image_size": 64}, dict(CPU_CNN_TRAIN), role="cnn"),
        # What the ablation (results/ablation*, docs/experiments.md) kept: a convolutional stem, the flattened token
        # grid as the read-out, and supervised pretraining on 100 random simulated fingertips. The first recipe
        # (patch stem, mean read-out; from scratch and MAE-pretrained) is the 2026-12-14 study in
        # results/cpu_2026-12-14/, the "before" of this one (`tactile-experiments report --before`): it sat at the
        # constant on tilt and shear. It is not rerun: on a 2-core box without AVX-512 the CNN alone trains 3x
        # slower than on the AMX box that study ran on, and both TacViTs would not fit in 90 minutes.
        Family(
            "tacvit_convflat_sim",
            "TacViT (conv stem, flatten, sim-pretrained)",
            "tacvit_ti16_128",
            dict(CPU_VIT_CONV_FLAT),
            dict(CPU_VIT_TRAIN),
            init="simsup",
        ),
    ),
    # 100 random fingertips (spread 1.5, their own seed, none of them the hand's) x 20 labelled frames, 5 epochs:
    # ~5 min of training on an idle 2-core box (17 min measured while two other trainings held the cores).
    sim_pretrain=Pretrain(
        sim_fingertips=100, frames_per_fingertip=20, use_real=False, epochs=5, batch_size=64, lr=1e-3
    ),
)

_ABLATION_PROTOCOLS = (TR4_TEU, REAL_CROSS)
ABLATION = replace(
    CPU,
    name="ablation",
    description="TacViT read-out and stem on the cpu profile's data (Tr4-TeU, real cr_tactip -> franka_tactip_1)",
    families=(
        Family(
            "cnn",
            "CNN",
            "simple_cnn",
            {"image_size": 64},
            dict(CPU_CNN_TRAIN),
            role="cnn",
            protocols=_ABLATION_PROTOCOLS,
        ),
        Family(
            "tacvit",
            "TacViT (patch stem, mean)",
            "tacvit_ti16_128",
            dict(CPU_VIT),
            dict(CPU_VIT_TRAIN),
            protocols=_ABLATION_PROTOCOLS,
        ),
        Family(
            "tacvit_conv",
            "TacViT (conv stem, mean)",
            "tacvit_ti16_128",
            dict(CPU_VIT_CONV),
            dict(CPU_VIT_TRAIN),
            protocols=_ABLATION_PROTOCOLS,
        ),
        Family(
            "tacvit_flat",
            "TacViT (patch stem, flatten)",
            "tacvit_ti16_128",
            dict(CPU_VIT_FLAT),
            dict(CPU_VIT_TRAIN),
            protocols=_ABLATION_PROTOCOLS,
        ),
        Family(
            "tacvit_convflat",
            "TacViT (conv stem, flatten)",
            "tacvit_ti16_128",
            dict(CPU_VIT_CONV_FLAT),
            dict(CPU_VIT_TRAIN),
            protocols=_ABLATION_PROTOCOLS,
        ),
        Family(
            "tacvit_convflat_sim",
            "TacViT (conv stem, flatten, sim-pretrained)",
            "tacvit_ti16_128",
            dict(CPU_VIT_CONV_FLAT),
            dict(CPU_VIT_TRAIN),
            init="simsup",
            protocols=_ABLATION_PROTOCOLS,
        ),
        # The CNN from the same supervised sim pretraining (in its own architecture): whether what the TacViT gains
        # from that start is the start's or the transformer's (2026-12-24).
        Family(
            "cnn_sim",
            "CNN (sim-pretrained)",
            "simple_cnn",
            {"image_size": 64},
            dict(CPU_CNN_TRAIN),
            init="simsup",
            protocols=_ABLATION_PROTOCOLS,
        ),
    ),
    pretrain=None,
    # 100 random fingertips (spread 1.5, their own seed) x 20 labelled frames, 5 epochs: ~5 min of training on an
    # idle 2-core box (17 min measured while two other trainings held the cores).
    sim_pretrain=Pretrain(
        sim_fingertips=100, frames_per_fingertip=20, use_real=False, epochs=5, batch_size=64, lr=1e-3
    ),
)

# The paper: ViT-B/16 at 224 px from google/vit-base-patch16-224 (local snapshot via --pretrained), LoRA on the
# attention projections, gradual unfreezing, and the group's CNN at 128 px. Bigger hand, all real frames.
PAPER = Profile(
    name="paper",
    description="the paper's setting (ViT-B/16 224 px, ImageNet init, LoRA + gradual unfreezing); for a GPU",
    size=224,
    sim=SimData(sensors=5, per_sensor=2000, seed=0),
    real=RealData(limit=None),
    splits=Splits(test_fraction=0.2, val_fraction=0.1),
    families=(
        Family(
            "cnn", "CNN", "simple_cnn", {"image_size": 128}, {"epochs": 100, "batch_size": 16}, role="cnn", size=128
        ),
        Family("tacvit", "TacViT", "tacvit_b16_224", {}, {"epochs": 50, "batch_size": 16}, init="imagenet"),
    ),
    pretrain=None,
    device="auto",
)

PROFILES: dict[str, Profile] = {p.name: p for p in (SMOKE, CPU, ABLATION, PAPER)}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}") from None


__all__ = ["Profile", "Family", "SimData", "RealData", "Splits", "Pretrain", "PROFILES", "get_profile", "replace"]
