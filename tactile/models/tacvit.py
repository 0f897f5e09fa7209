"""TacViT: a ViT encoder with LoRA adapters and a ReLU MLP regression head on the CLS token.

The encoder is transformers' ``ViTModel`` (no pooler: the head reads the final-layer-normed CLS token).
LoRA adapters (peft) sit on the attention projections, named ``q_proj``/``k_proj``/``v_proj`` in
transformers 5.x. A fresh adapter is a no-op (peft initialises ``lora_B`` to zero), so a pretrained
encoder starts exactly as it was; :meth:`TacViT.merge_lora` folds the adapters into the base weights
(peft ``merge_and_unload``) for the served artefact, and ``lora_merged=True`` in the config builds that
plain encoder again when a merged checkpoint is loaded.

Grey input and colour snapshots: the encoder keeps the input channel count of the weights it was
initialised from (``num_channels``: 3 for an ImageNet snapshot, 1 for a tactile-pretrained or scratch
encoder). A grey ``(B, 1, S, S)`` frame is repeated to the encoder's channel count, then normalised with
the snapshot's ``image_mean``/``image_std`` (``preprocessor_config.json``; 0.5/0.5, the ViT default,
otherwise). Repeating costs only the patch-embedding convolution and keeps pretrained weights bit-exact.

Pretrained weights come from a local folder only, never the hub (:func:`load_pretrained_encoder`).
"""

from __future__ import annotations

import json
import math
import re
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn

from tactile.models import register_model

LORA_TARGETS = ("q_proj", "k_proj", "v_proj")
_LAYER_RE = re.compile(r"\.layers\.(\d+)\.")


class PretrainedError(ValueError):
    """A pretrained-encoder path that cannot be used, with what was expected."""


# The snapshot config keys that define the encoder's shape, mapped to TacViT's config names.
_SHAPE_KEYS = {
    "hidden_size": "hidden_size",
    "num_hidden_layers": "num_layers",
    "num_attention_heads": "num_heads",
    "intermediate_size": "intermediate_size",
    "patch_size": "patch_size",
}
# Keys the snapshot decides without being part of a preset's identity.
_ADOPTED_KEYS = {
    "num_channels": "num_channels",
    "qkv_bias": "qkv_bias",
    "layer_norm_eps": "layer_norm_eps",
    "hidden_act": "hidden_act",
}


@contextmanager
def _quiet_transformers():
    """transformers prints loading reports and model-type warnings; we report problems ourselves."""
    from transformers.utils import logging as hf_logging

    level = hf_logging.get_verbosity()
    bars = hf_logging.is_progress_bar_enabled()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        hf_logging.set_verbosity(level)
        if bars:
            hf_logging.enable_progress_bar()


def read_snapshot_config(path: str | Path) -> dict:
    """Check a pretrained-encoder folder and return its ``config.json``."""
    p = Path(path)
    expected = (
        "a Hugging Face snapshot folder with config.json and model.safetensors "
        "(save_pretrained of a ViTModel, ViTForImageClassification, ViTMAEModel or ViTMAEForPreTraining)"
    )
    if not p.exists():
        raise PretrainedError(f"pretrained encoder {p}: no such folder; expected {expected}")
    if not p.is_dir():
        raise PretrainedError(f"pretrained encoder {p}: not a folder; expected {expected}")
    if not (p / "config.json").is_file():
        raise PretrainedError(f"pretrained encoder {p}: no config.json; expected {expected}")
    if not ((p / "model.safetensors").is_file() or (p / "model.safetensors.index.json").is_file()):
        pickled = [f.name for f in p.iterdir() if f.suffix in {".bin", ".pt", ".pth", ".ckpt"}]
        extra = (
            f" (found {', '.join(pickled)}: pickle weights are never loaded; convert them to safetensors)"
            if pickled
            else ""
        )
        raise PretrainedError(f"pretrained encoder {p}: no model.safetensors{extra}; expected {expected}")
    try:
        cfg = json.loads((p / "config.json").read_text())
    except json.JSONDecodeError as e:
        raise PretrainedError(f"pretrained encoder {p}: config.json is not valid JSON ({e})") from None
    if cfg.get("model_type") not in {"vit", "vit_mae"}:
        raise PretrainedError(
            f"pretrained encoder {p}: config.json has model_type {cfg.get('model_type')!r}; expected 'vit' or 'vit_mae'"
        )
    return cfg


def _snapshot_norm(path: Path, channels: int) -> tuple[list[float], list[float]] | None:
    pp = path / "preprocessor_config.json"
    if not pp.is_file():
        return None
    try:
        raw = json.loads(pp.read_text())
    except json.JSONDecodeError:
        return None
    mean, std = raw.get("image_mean"), raw.get("image_std")
    if not (isinstance(mean, list) and isinstance(std, list) and len(mean) == len(std) == channels):
        return None
    return [float(m) for m in mean], [float(s) for s in std]


def resize_position_embeddings(pos: torch.Tensor, grid: int) -> torch.Tensor:
    """``(1, 1 + g*g, D)`` -> ``(1, 1 + grid*grid, D)``: bicubic on the patch grid, CLS kept (as transformers)."""
    n = pos.shape[1] - 1
    g = int(round(math.sqrt(n)))
    if g * g != n:
        raise PretrainedError(f"position embeddings of {n} patches are not a square grid")
    if g == grid:
        return pos
    cls, patches = pos[:, :1], pos[:, 1:]
    d = pos.shape[-1]
    patches = patches.reshape(1, g, g, d).permute(0, 3, 1, 2).float()
    patches = nn.functional.interpolate(patches, size=(grid, grid), mode="bicubic", align_corners=False)
    patches = patches.permute(0, 2, 3, 1).reshape(1, grid * grid, d).to(pos.dtype)
    return torch.cat([cls, patches], dim=1)


def snapshot_settings(path: str | Path) -> dict:
    """The encoder shape a snapshot folder declares (TacViT config names), without loading weights."""
    from transformers import ViTConfig

    read_snapshot_config(path)
    with _quiet_transformers():
        try:
            cfg = ViTConfig.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError) as e:
            raise PretrainedError(f"pretrained encoder {path}: unreadable config.json ({e})") from None
    return {ours: getattr(cfg, theirs) for theirs, ours in {**_SHAPE_KEYS, **_ADOPTED_KEYS}.items()}


def load_pretrained_encoder(path: str | Path, image_size: int) -> tuple[dict[str, torch.Tensor], dict]:
    """Encoder tensors (``ViTModel`` key names, position embeddings resized to ``image_size``) and the
    snapshot's settings, from a local folder. MAE checkpoints load through the same path: ViTMAE's encoder
    has ViTModel's module names, and ``vit.`` prefixes / old key layouts are mapped by transformers."""
    from transformers import ViTModel

    p = Path(path)
    cfg = read_snapshot_config(p)
    with _quiet_transformers():
        try:
            enc, info = ViTModel.from_pretrained(
                str(p), local_files_only=True, use_safetensors=True, add_pooling_layer=False, output_loading_info=True
            )
        except (OSError, ValueError, RuntimeError) as e:
            raise PretrainedError(f"pretrained encoder {p}: could not be loaded as a ViT encoder ({e})") from None
    missing = sorted(info.get("missing_keys") or [])
    mismatched = info.get("mismatched_keys") or []
    if missing or mismatched:
        raise PretrainedError(
            f"pretrained encoder {p}: its weights do not fit a ViT encoder of its own config.json "
            f"(missing {missing[:5]}{' ...' if len(missing) > 5 else ''}, mismatched {list(mismatched)[:5]})"
        )
    patch = int(enc.config.patch_size)
    if image_size % patch:
        raise PretrainedError(f"image size {image_size} is not a multiple of the snapshot's patch size {patch}")
    state = {k: v.detach().clone() for k, v in enc.state_dict().items()}
    key = "embeddings.position_embeddings"
    state[key] = resize_position_embeddings(state[key], image_size // patch)
    settings = {
        ours: cfg.get(theirs, getattr(enc.config, theirs)) for theirs, ours in {**_SHAPE_KEYS, **_ADOPTED_KEYS}.items()
    }
    settings["snapshot_image_size"] = int(enc.config.image_size)
    settings["model_type"] = cfg.get("model_type")
    norm = _snapshot_norm(p, int(settings["num_channels"]))
    if norm is not None:
        settings["pixel_mean"], settings["pixel_std"] = norm
    return state, settings


class ConvStem(nn.Sequential):
    """Stands where ViT's patch projection stood; ``weight`` is there because ``ViTModel.forward`` casts its
    input to ``projection.weight.dtype``."""

    @property
    def weight(self) -> torch.Tensor:
        return self[0].weight


def conv_stem(channels: int, hidden: int, patch: int) -> ConvStem:
    """log2(patch) stride-2 3x3 conv + BN + ReLU stages (widths doubling up to ``hidden``), then a 1x1 conv
    to ``hidden``: maps ``(B, C, S, S)`` to ``(B, hidden, S/patch, S/patch)``, as the patch projection does."""
    stages = int(math.log2(patch))
    widths = [max(8, hidden >> (stages - 1 - i)) for i in range(stages)]
    layers: list[nn.Module] = []
    c = channels
    for w in widths:
        layers += [nn.Conv2d(c, w, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
        c = w
    layers.append(nn.Conv2d(c, hidden, 1))
    return ConvStem(*layers)


class TacViT(nn.Module):
    def __init__(
        self,
        num_targets: int = 6,
        image_size: int = 128,
        patch_size: int = 16,
        hidden_size: int = 384,
        num_layers: int = 12,
        num_heads: int = 6,
        intermediate_size: int | None = None,
        num_channels: int = 1,
        qkv_bias: bool = True,
        layer_norm_eps: float = 1e-12,
        hidden_act: str = "gelu",
        dropout: float = 0.0,
        attention_dropout: float = 0.0,
        pixel_mean: list[float] | tuple[float, ...] = (0.5,),
        pixel_std: list[float] | tuple[float, ...] = (0.5,),
        lora_r: int = 8,
        lora_alpha: int = 16,
        lora_dropout: float = 0.1,
        lora_targets: list[str] | tuple[str, ...] = LORA_TARGETS,
        lora_merged: bool = False,
        head_hidden: list[int] | tuple[int, ...] = (512, 256, 128),
        head_dropout: float = 0.0,
        # What the head reads: "cls" (the paper, and what ImageNet ViTs were trained to fill), "mean" of the
        # patch tokens, which a ViT trained from scratch on a few thousand frames learns from much sooner, or
        # "flatten": every patch token projected to `flatten_dim` values, concatenated in grid order. Tilt and shear
        # are where on the skin the pins move, not how much they move on average: a mean throws that layout away
        # and a CLS token must learn to attend for it, while the flattened grid hands it to the head as the
        # baseline CNN's fully connected layer gets its feature map.
        pooling: str = "cls",
        flatten_dim: int = 16,
        # How pixels become tokens: "patch" (one strided PxP convolution, the ViT's own) or "conv": a stack of
        # stride-2 3x3 convolutions with batch norm down to the patch grid, then a 1x1 projection (Xiao et al.
        # 2021, "Early convolutions help transformers see better"). Pins are a few pixels wide and move by
        # fractions of a patch under contact; a patchify stem sees each pin cut at arbitrary patch borders, a
        # convolutional one sees it whole and gives the tokens a translation-equivariant start.
        stem: str = "patch",
        pretrained: str | Path | None = None,
    ):
        super().__init__()
        from transformers import ViTConfig, ViTModel

        state = None
        self.pretrained_from: str | None = None
        if pretrained is not None:
            snap = snapshot_settings(pretrained)
            ours = {
                "hidden_size": hidden_size,
                "num_layers": num_layers,
                "num_heads": num_heads,
                "intermediate_size": intermediate_size or 4 * hidden_size,
                "patch_size": patch_size,
            }
            wrong = {k: (ours[k], snap[k]) for k in _SHAPE_KEYS.values() if int(ours[k]) != int(snap[k])}
            if wrong:
                detail = ", ".join(f"{k} {a} here vs {b} in the snapshot" for k, (a, b) in wrong.items())
                raise PretrainedError(
                    f"pretrained encoder {pretrained} does not match this architecture ({detail}); "
                    "pick the preset of the snapshot's size (e.g. tacvit_b16_224 for ViT-B/16) or pass matching config"
                )
            state, snap = load_pretrained_encoder(pretrained, image_size)
            num_channels = int(snap["num_channels"])
            qkv_bias, layer_norm_eps, hidden_act = (
                bool(snap["qkv_bias"]),
                float(snap["layer_norm_eps"]),
                snap["hidden_act"],
            )
            if "pixel_mean" in snap:
                pixel_mean, pixel_std = snap["pixel_mean"], snap["pixel_std"]
            self.pretrained_from = str(Path(pretrained).resolve())
        if stem not in ("patch", "conv"):
            raise ValueError(f"stem must be 'patch' or 'conv', got {stem!r}")
        if stem == "conv" and (patch_size & (patch_size - 1) or patch_size < 2):
            raise ValueError(f"a convolutional stem needs a power-of-two patch size, got {patch_size}")
        if stem == "conv" and pretrained is not None:
            raise PretrainedError(
                "a convolutional stem cannot take a pretrained ViT's patch embedding; use stem 'patch'"
            )
        if pooling not in ("cls", "mean", "flatten"):
            raise ValueError(f"pooling must be 'cls', 'mean' or 'flatten', got {pooling!r}")
        if flatten_dim < 1:
            raise ValueError(f"flatten_dim must be >= 1, got {flatten_dim}")
        if image_size % patch_size:
            raise ValueError(f"image size {image_size} is not a multiple of the patch size {patch_size}")
        if hidden_size % num_heads:
            raise ValueError(f"hidden size {hidden_size} is not divisible by {num_heads} heads")
        intermediate_size = int(intermediate_size or 4 * hidden_size)
        mean = [float(m) for m in pixel_mean]
        std = [float(s) for s in pixel_std]
        if len(mean) == 1:
            mean, std = mean * num_channels, std * num_channels
        if len(mean) != num_channels or len(std) != num_channels or min(std) <= 0:
            raise ValueError(f"pixel_mean/pixel_std need {num_channels} values with std > 0, got {mean}, {std}")

        self.num_targets = int(num_targets)
        self.config = {
            "num_targets": int(num_targets),
            "image_size": int(image_size),
            "patch_size": int(patch_size),
            "hidden_size": int(hidden_size),
            "num_layers": int(num_layers),
            "num_heads": int(num_heads),
            "intermediate_size": intermediate_size,
            "num_channels": int(num_channels),
            "qkv_bias": bool(qkv_bias),
            "layer_norm_eps": float(layer_norm_eps),
            "hidden_act": str(hidden_act),
            "dropout": float(dropout),
            "attention_dropout": float(attention_dropout),
            "pixel_mean": mean,
            "pixel_std": std,
            "lora_r": int(lora_r),
            "lora_alpha": int(lora_alpha),
            "lora_dropout": float(lora_dropout),
            "lora_targets": list(lora_targets),
            "lora_merged": bool(lora_merged),
            "head_hidden": [int(h) for h in head_hidden],
            "head_dropout": float(head_dropout),
            "pooling": str(pooling),
            "flatten_dim": int(flatten_dim),
            "stem": str(stem),
        }
        vit_cfg = ViTConfig(
            hidden_size=hidden_size,
            num_hidden_layers=num_layers,
            num_attention_heads=num_heads,
            intermediate_size=intermediate_size,
            image_size=image_size,
            patch_size=patch_size,
            num_channels=num_channels,
            qkv_bias=qkv_bias,
            layer_norm_eps=layer_norm_eps,
            hidden_act=hidden_act,
            hidden_dropout_prob=dropout,
            attention_probs_dropout_prob=attention_dropout,
        )
        encoder = ViTModel(vit_cfg, add_pooling_layer=False)
        if stem == "conv":
            encoder.embeddings.patch_embeddings.projection = conv_stem(num_channels, hidden_size, patch_size)
        if state is not None:
            encoder.load_state_dict(state, strict=True)
        self.encoder = encoder
        if self.has_lora:
            from peft import LoraConfig, LoraModel

            lora = LoraConfig(
                r=lora_r, lora_alpha=lora_alpha, lora_dropout=lora_dropout, target_modules=list(lora_targets)
            )
            self.encoder = LoraModel(encoder, lora, "default")
        # peft freezes the base weights; which parameters train is the trainer's unfreezing schedule.
        for p in self.parameters():
            p.requires_grad_(True)
        # Not persistent: the values live in the config, the checkpoint holds only learnt tensors.
        self.register_buffer("pixel_mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)

        layers: list[nn.Module] = []
        d = hidden_size
        if pooling == "flatten":
            self.head_proj = nn.Linear(hidden_size, flatten_dim)
            d = flatten_dim * (image_size // patch_size) ** 2
        for h in self.config["head_hidden"]:
            layers += [nn.Linear(d, h), nn.ReLU(inplace=True), nn.Dropout(head_dropout)]
            d = h
        layers.append(nn.Linear(d, num_targets))
        self.head = nn.Sequential(*layers)

    @property
    def has_lora(self) -> bool:
        return self.config["lora_r"] > 0 and not self.config["lora_merged"]

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """What the regression head reads: the final-layer-normed CLS token, the mean of the patch tokens, or the
        patch tokens projected and flattened in grid order."""
        c = self.config["num_channels"]
        if x.shape[1] != c:
            x = x.expand(-1, c, -1, -1)
        x = (x - self.pixel_mean) / self.pixel_std
        h = self.encoder(pixel_values=x).last_hidden_state
        pooling = self.config["pooling"]
        if pooling == "flatten":
            return self.head_proj(h[:, 1:]).flatten(1)
        return h[:, 1:].mean(1) if pooling == "mean" else h[:, 0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))

    @contextmanager
    def adapters_disabled(self):
        """Run the base encoder alone (for checking that a fresh adapter changes nothing)."""
        if not self.has_lora:
            yield
            return
        self.encoder.disable_adapter_layers()
        try:
            yield
        finally:
            self.encoder.enable_adapter_layers()

    def merge_lora(self) -> None:
        """Fold the adapters into the attention weights (peft ``merge_and_unload``); the config records it."""
        if not self.has_lora:
            return
        self.encoder = self.encoder.merge_and_unload()
        self.config["lora_merged"] = True

    def param_group(self, group: str) -> list[str]:
        """Parameter names of an unfreezing group: ``head``, ``lora``, ``blocksK`` (the last K encoder
        blocks' own weights and the final layer norm), ``all``."""
        names = [n for n, _ in self.named_parameters()]
        if group == "head":
            return [n for n in names if n.startswith(("head.", "head_proj."))]
        if group == "lora":
            if not self.has_lora:
                raise ValueError("this TacViT has no LoRA adapters (lora_r=0 or merged); drop 'lora' from the schedule")
            return [n for n in names if "lora_" in n]
        if group == "all":
            return names
        m = re.fullmatch(r"blocks(\d+)", group)
        if m:
            k = int(m.group(1))
            n_layers = self.config["num_layers"]
            if not 1 <= k <= n_layers:
                raise ValueError(f"{group!r}: this encoder has {n_layers} blocks")
            first = n_layers - k
            out = []
            for n in names:
                if "lora_" in n or n.startswith(("head.", "head_proj.")):
                    continue
                lm = _LAYER_RE.search(n)
                if (
                    (lm and int(lm.group(1)) >= first)
                    or n.endswith(("encoder.layernorm.weight", "encoder.layernorm.bias"))
                    or ".model.layernorm." in n
                ):
                    out.append(n)
            return out
        raise ValueError(f"unknown unfreezing group {group!r}; TacViT has head, lora, blocksK (e.g. blocks4), all")


# Presets. Widths/depths/heads are the standard ViT sizes (Dosovitskiy et al.; DeiT for S and Ti).
_PRESETS = {
    "tacvit_b16_224": (
        dict(image_size=224, hidden_size=768, num_layers=12, num_heads=12, intermediate_size=3072),
        "TacViT paper model: ViT-B/16 at 224 px (google/vit-base-patch16-224 layout) + LoRA + MLP head",
        224,
    ),
    "tacvit_s16_128": (
        dict(image_size=128, hidden_size=384, num_layers=12, num_heads=6, intermediate_size=1536),
        "CPU TacViT: ViT-S/16 at 128 px + LoRA + MLP head",
        128,
    ),
    "tacvit_ti16_128": (
        dict(image_size=128, hidden_size=192, num_layers=12, num_heads=3, intermediate_size=768),
        "CPU TacViT: ViT-Ti/16 at 128 px + LoRA + MLP head",
        128,
    ),
    "tacvit_test": (
        dict(
            image_size=32,
            hidden_size=32,
            num_layers=2,
            num_heads=2,
            intermediate_size=64,
            lora_r=4,
            lora_alpha=8,
            head_hidden=[32, 16, 16],
        ),
        "tiny TacViT for tests: hidden 32, 2 layers, 2 heads, 32 px",
        32,
    ),
}


def _tacvit_defaults(preset: dict) -> dict:
    import inspect

    sig = inspect.signature(TacViT.__init__)
    base = {k: p.default for k, p in sig.parameters.items() if k != "self" and p.default is not inspect.Parameter.empty}
    base.pop("pretrained")
    out = {**base, **preset}
    for k, v in out.items():
        if isinstance(v, tuple):
            out[k] = list(v)
    return out


def _register(name: str, preset: dict, description: str, size: int) -> None:
    def build(**config) -> TacViT:
        return TacViT(**{**preset, **config})

    build.__name__ = name
    register_model(name, description=description, default_size=size, defaults=_tacvit_defaults(preset))(build)


for _name, (_preset, _desc, _size) in _PRESETS.items():
    _register(_name, _preset, _desc, _size)
