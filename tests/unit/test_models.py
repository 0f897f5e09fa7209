"""Models, the checkpoint format and the predictor: registry, TacViT + LoRA, pretrained loading, safetensors-only loads."""

import json
import pickle
import re

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from tactile.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    load_model,
    read_manifest,
    save_checkpoint,
    validate_checkpoint,
)
from tactile.models import create_model, list_models, merge_lora, model_info
from tactile.models.tacvit import PretrainedError
from tactile.predictor import Predictor
from tactile.preprocess import PreprocessParams
from tactile.targets import TargetSpec

SPEC3 = TargetSpec(names=("z", "Rx", "Ry"), ranges={"z": (1.0, 5.0), "Rx": (-25.0, 25.0), "Ry": (-25.0, 25.0)})


def _meta(model, arch, size):
    return CheckpointMeta(arch=arch, config=model.config, preprocess=PreprocessParams(size=size), targets=SPEC3)


def _randomise_lora(model, seed=0):
    """A trained adapter is not zero; give lora_B values so merging has something to fold."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.copy_(torch.randn(p.shape, generator=g) * 0.2)


def _vit_config(**kw):
    from transformers import ViTConfig

    base = dict(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=32,
        patch_size=16,
        num_channels=1,
    )
    return ViTConfig(**{**base, **kw})


# ---------------------------------------------------------------- registry
def test_registry_lists_the_paper_models_and_the_baseline():
    names = list_models()
    for n in ("simple_cnn", "simple_cnn_lite", "tacvit_b16_224", "tacvit_s16_128", "tacvit_ti16_128", "tacvit_test"):
        assert n in names
    lite, full = create_model("simple_cnn_lite"), create_model("simple_cnn", image_size=64)
    assert lite.config["filters"] == 16 and lite.config["kernels"] == [7, 5, 5, 3] and lite.config["image_size"] == 64
    assert sum(p.numel() for p in lite.parameters()) < sum(p.numel() for p in full.parameters()) / 2
    info = model_info("tacvit_b16_224")
    assert info["default_size"] == 224 and info["config"]["hidden_size"] == 768 and info["config"]["num_heads"] == 12
    assert info["description"]
    with pytest.raises(ValueError, match="simple_cnn"):
        create_model("resnet_nope")


@pytest.mark.parametrize("name", [n for n in list_models() if n != "tacvit_b16_224"])
def test_every_architecture_builds_and_maps_frames_to_targets(name):
    torch.manual_seed(0)
    s = model_info(name)["default_size"]
    model = create_model(name, num_targets=3).eval()
    x = torch.rand(2, 1, s, s)
    with torch.inference_mode():
        y, f = model(x), model.features(x)
    assert y.shape == (2, 3) and y.dtype == torch.float32 and torch.isfinite(y).all()
    assert f.ndim == 2 and f.shape[0] == 2
    assert model.num_targets == 3
    # the config is the full constructor kwargs, JSON-serialisable, and rebuilds the same architecture
    cfg = json.loads(json.dumps(model.config))
    again = create_model(name, **cfg)
    assert {k: v.shape for k, v in again.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}


def test_vit_b16_preset_has_the_vit_base_encoder():
    model = create_model("tacvit_b16_224", num_targets=6, lora_r=0)
    enc = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("head."))
    # ViT-B/16 at 224 without the pooler is 85,798,656 parameters with RGB input; grey input saves 2 of the
    # 3 input-channel slices of the 768x3x16x16 patch projection.
    assert enc == 85_798_656 - 2 * 768 * 16 * 16
    assert model.config["image_size"] == 224 and model.config["patch_size"] == 16


def test_simple_cnn_is_the_bristol_baseline():
    m = create_model("simple_cnn", num_targets=3)
    convs = [l for l in m.conv if isinstance(l, torch.nn.Conv2d)]
    assert [c.kernel_size[0] for c in convs] == [11, 9, 7, 5] and all(c.out_channels == 32 for c in convs)
    assert sum(isinstance(l, torch.nn.BatchNorm2d) for l in m.conv) == 4
    fcs = [l for l in m.fc if isinstance(l, torch.nn.Linear)]
    assert [f.out_features for f in fcs] == [512, 512] and fcs[0].in_features == 32 * 8 * 8
    assert m.out.out_features == 3


def _pin_frames(n: int, size: int, seed: int = 0) -> torch.Tensor:
    """Frames of bright dots on black, a TacTip's pins after thresholding, in [0, 1] (n, 1, size + 1, size + 1)."""
    from support import tip_image
    from tactile.preprocess import preprocess

    rng = np.random.default_rng(seed)
    params = PreprocessParams(size=size + 1, thresh=(11, -5))
    return torch.from_numpy(np.stack([preprocess(tip_image(rng), params) for _ in range(n)])).float()[:, None] / 255.0


def test_blurmax_cnn_keeps_the_max_pool_networks_tensors_and_grid_and_is_steadier_under_a_1px_shift():
    """An anti-aliased max-pool (Zhang 2019) down-samples to the same grid as nn.MaxPool2d and adds no tensor to the
    checkpoint, so the same weights load in either; under a 1-px shift of the pins its output moves less."""
    torch.manual_seed(0)
    plain = create_model("simple_cnn", num_targets=3, image_size=64).eval()
    blur = create_model("simple_cnn", num_targets=3, image_size=64, pool="blurmax").eval()
    assert blur.config["pool"] == "blurmax" and "pool" not in plain.config  # max-pool checkpoints keep their config
    assert blur.state_dict().keys() == plain.state_dict().keys()
    blur.load_state_dict(plain.state_dict())
    x = _pin_frames(8, 64)
    here, shifted = x[..., :64, :64], x[..., 1:, 1:]
    change = {}
    with torch.inference_mode():
        for name, model in (("max", plain), ("blurmax", blur)):
            y = model.conv(here)
            assert y.shape == (8, 32, 4, 4)  # 64 px / 2^4, the grid the FC layers were built for
            change[name] = ((model.conv(shifted) - y).abs().mean() / y.abs().mean()).item()
        # channels_last (what the calibration runs) gives what NCHW gives
        nchw = blur(here)
        blur.to(memory_format=torch.channels_last)
        nhwc = blur(here.contiguous(memory_format=torch.channels_last))
        torch.testing.assert_close(nhwc, nchw, rtol=1e-5, atol=1e-6)
    assert change["blurmax"] < 0.5 * change["max"], change
    # serving takes a faster route to the same maxima than training (which needs max_pool2d's backward)
    fresh = create_model("simple_cnn", num_targets=3, image_size=64, pool="blurmax").eval()
    fresh.load_state_dict(plain.state_dict())
    with torch.no_grad():
        served = fresh(here)
    assert torch.equal(fresh(here).detach(), served)
    with pytest.raises(ValueError, match="max, blurmax"):
        create_model("simple_cnn", pool="avg")


# ---------------------------------------------------------------- LoRA
def test_lora_sits_on_the_attention_projections():
    m = create_model("tacvit_test", num_targets=3)
    lora = [n for n, _ in m.named_parameters() if "lora_" in n]
    assert lora and all(re.search(r"attention\.(q|k|v)_proj\.lora_[AB]\.", n) for n in lora)
    assert len(lora) == 2 * 3 * m.config["num_layers"]


def test_fresh_lora_adapter_is_a_no_op():
    torch.manual_seed(0)
    m = create_model("tacvit_test", num_targets=3).eval()
    x = torch.rand(4, 1, 32, 32)
    with torch.inference_mode():
        with_adapters = m(x)
        with m.adapters_disabled():
            base = m(x)
    assert torch.equal(with_adapters, base)
    # and the check can fail: a non-zero adapter changes the output
    _randomise_lora(m)
    with torch.inference_mode():
        assert not torch.allclose(m(x), base, atol=1e-4)


def test_merged_and_unmerged_lora_agree_and_round_trip(tmp_path):
    torch.manual_seed(0)
    m = create_model("tacvit_test", num_targets=3).eval()
    _randomise_lora(m)
    x = torch.rand(4, 1, 32, 32)
    with torch.inference_mode():
        before = m(x)
    merge_lora(m)
    assert m.config["lora_merged"] is True and not any("lora_" in n for n, _ in m.named_parameters())
    with torch.inference_mode():
        after = m(x)
    assert (after - before).abs().max().item() < 1e-4
    out = save_checkpoint(m, _meta(m, "tacvit_test", 32), tmp_path / "ck")
    meta = read_manifest(out / "manifest.json")
    assert meta.lora_merged is True and meta.config["lora_merged"] is True
    loaded = load_model(out / "model.safetensors", meta)
    with torch.inference_mode():
        assert torch.equal(loaded(x), after)


# ---------------------------------------------------------------- checkpoints
@pytest.mark.parametrize(
    "arch,size,config", [("simple_cnn", 32, {}), ("simple_cnn", 32, {"pool": "blurmax"}), ("tacvit_test", 32, {})]
)
def test_checkpoint_round_trip_is_exact(tmp_path, arch, size, config):
    torch.manual_seed(1)
    m = create_model(arch, num_targets=3, image_size=size, **config).eval()
    if arch.startswith("tacvit"):
        _randomise_lora(m)
    out = save_checkpoint(m, _meta(m, arch, size), tmp_path)
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest) == {"checkpoint"} and manifest["checkpoint"]["arch"] == arch
    loaded = load_model(out / "model.safetensors", read_manifest(manifest))
    assert not loaded.training
    for k, v in m.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    x = torch.rand(3, 1, size, size)
    with torch.inference_mode():
        assert torch.equal(loaded(x), m(x))
    validate_checkpoint(out / "model.safetensors", manifest)


def test_mean_pooling_reads_the_patch_tokens_and_survives_a_checkpoint(tmp_path):
    torch.manual_seed(2)
    cls = create_model("tacvit_test", num_targets=3, image_size=32, lora_r=0).eval()
    mean = create_model("tacvit_test", num_targets=3, image_size=32, lora_r=0, pooling="mean").eval()
    mean.load_state_dict(cls.state_dict())  # same weights: only the read-out differs
    x = torch.rand(2, 1, 32, 32)
    with torch.inference_mode():
        tokens = cls.encoder(pixel_values=(x - 0.5) / 0.5).last_hidden_state
        assert torch.allclose(cls.features(x), tokens[:, 0]) and torch.allclose(mean.features(x), tokens[:, 1:].mean(1))
        assert not torch.allclose(cls(x), mean(x))
    out = save_checkpoint(mean, _meta(mean, "tacvit_test", 32), tmp_path)
    loaded = load_model(out / "model.safetensors", read_manifest(out))
    assert loaded.config["pooling"] == "mean"
    with torch.inference_mode():
        assert torch.equal(loaded(x), mean(x))
    with pytest.raises(ValueError, match="pooling"):
        create_model("tacvit_test", pooling="max")


def _saved_cnn(tmp_path):
    m = create_model("simple_cnn", num_targets=3, image_size=32)
    out = save_checkpoint(m, _meta(m, "simple_cnn", 32), tmp_path / "ck")
    return out / "model.safetensors", read_manifest(out)


def test_wrong_shape_missing_and_unexpected_tensors_are_refused_by_name(tmp_path):
    weights, meta = _saved_cnn(tmp_path)
    tensors = load_file(weights)
    bad = dict(tensors, **{"out.weight": torch.zeros(4, 512)})
    save_file(bad, tmp_path / "shape.safetensors")
    with pytest.raises(CheckpointError, match=r"out\.weight.*shape"):
        load_model(tmp_path / "shape.safetensors", meta)
    missing = {k: v for k, v in tensors.items() if k != "fc.1.bias"}
    save_file(missing, tmp_path / "missing.safetensors")
    with pytest.raises(CheckpointError, match=r"missing tensor 'fc\.1\.bias'"):
        load_model(tmp_path / "missing.safetensors", meta)
    save_file(dict(tensors, extra=torch.zeros(1)), tmp_path / "extra.safetensors")
    with pytest.raises(CheckpointError, match="unexpected tensor 'extra'"):
        load_model(tmp_path / "extra.safetensors", meta)
    nan = dict(tensors, **{"out.bias": torch.full((3,), float("nan"))})
    save_file(nan, tmp_path / "nan.safetensors")
    with pytest.raises(CheckpointError, match=r"out\.bias.*NaN"):
        load_model(tmp_path / "nan.safetensors", meta)
    # a config that disagrees with the weights (more targets) is refused too
    wider = meta.model_copy(update={"config": {**meta.config, "num_targets": 4}})
    with pytest.raises(CheckpointError):
        load_model(weights, wider)


class _Boom:
    """Unpickling this writes a marker file: proof that a loader executed a pickle."""

    marker = None

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


@pytest.mark.parametrize("kind", ["pickle", "torch.save"])
def test_pickle_files_are_refused_without_unpickling(tmp_path, kind):
    _, meta = _saved_cnn(tmp_path)
    marker = tmp_path / "executed"
    _Boom.marker = marker
    path = tmp_path / "model.safetensors"
    if kind == "pickle":
        path.write_bytes(pickle.dumps({"out.weight": _Boom()}))
    else:
        torch.save({"out.weight": _Boom()}, path)
    assert not marker.exists()
    with pytest.raises(CheckpointError, match="pickle"):
        load_model(path, meta)
    with pytest.raises(CheckpointError):
        validate_checkpoint(path, {"checkpoint": meta.model_dump(mode="json")})
    assert not marker.exists()


def test_truncated_weights_and_bad_manifests_are_clear_errors(tmp_path):
    weights, meta = _saved_cnn(tmp_path)
    data = weights.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cut.safetensors"):
        load_model(tmp_path / "cut.safetensors", meta)
    doc = {"checkpoint": meta.model_dump(mode="json")}
    with pytest.raises(CheckpointError, match="format"):
        read_manifest({"checkpoint": {**doc["checkpoint"], "format": 99}})
    no_targets = {k: v for k, v in doc["checkpoint"].items() if k != "targets"}
    with pytest.raises(CheckpointError, match="targets"):
        read_manifest({"checkpoint": no_targets})
    with pytest.raises(CheckpointError, match="unknown_arch|cannot build"):
        load_model(weights, meta.model_copy(update={"arch": "unknown_arch"}))
    (tmp_path / "m.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="JSON"):
        read_manifest(tmp_path / "m.json")


# ---------------------------------------------------------------- pretrained encoders
def test_pretrained_vit_snapshot_loads_its_weights(tmp_path):
    from transformers import ViTModel

    torch.manual_seed(3)
    vit = ViTModel(_vit_config(), add_pooling_layer=False)
    vit.save_pretrained(tmp_path / "snap")
    m = create_model("tacvit_test", num_targets=3, pretrained=str(tmp_path / "snap"))
    assert m.pretrained_from == str((tmp_path / "snap").resolve())
    enc = m.encoder.model
    assert torch.equal(enc.layers[1].attention.v_proj.base_layer.weight, vit.layers[1].attention.v_proj.weight)
    assert torch.equal(enc.embeddings.position_embeddings, vit.embeddings.position_embeddings)
    assert "pretrained" not in m.config  # a checkpoint rebuilds from its own weights, never from the path
    # the fresh adapter leaves the pretrained encoder's features unchanged
    x = torch.rand(2, 1, 32, 32)
    with torch.inference_mode():
        ours = m.features(x)
        theirs = vit(pixel_values=(x - 0.5) / 0.5).last_hidden_state[:, 0]
    assert torch.allclose(ours, theirs, atol=1e-6)


def test_imagenet_style_classifier_snapshot_in_the_old_key_layout(tmp_path):
    """google/vit-base-patch16-224 is a 3-channel ViTForImageClassification with pre-5.x key names."""
    from transformers import ViTForImageClassification

    torch.manual_seed(4)
    clf = ViTForImageClassification(_vit_config(num_channels=3, image_size=64))
    clf.save_pretrained(tmp_path / "snap")
    (tmp_path / "snap" / "preprocessor_config.json").write_text(
        json.dumps({"image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225]})
    )
    sd = load_file(tmp_path / "snap" / "model.safetensors")

    def old(k):
        k = k.replace("vit.layers.", "vit.encoder.layer.")
        k = re.sub(
            r"attention\.([qkv])_proj",
            lambda m: "attention.attention." + {"q": "query", "k": "key", "v": "value"}[m.group(1)],
            k,
        )
        return (
            k.replace("attention.o_proj", "attention.output.dense")
            .replace("mlp.fc1", "intermediate.dense")
            .replace("mlp.fc2", "output.dense")
        )

    save_file({old(k): v for k, v in sd.items()}, tmp_path / "snap" / "model.safetensors", metadata={"format": "pt"})
    m = create_model("tacvit_test", num_targets=3, image_size=32, pretrained=str(tmp_path / "snap"))
    enc = m.encoder.model
    assert torch.equal(enc.layers[0].attention.q_proj.base_layer.weight, clf.vit.layers[0].attention.q_proj.weight)
    assert torch.equal(enc.layers[1].mlp.fc2.weight, clf.vit.layers[1].mlp.fc2.weight)
    # 64 px snapshot -> 32 px model: position embeddings interpolated from a 4x4 to a 2x2 grid
    assert enc.embeddings.position_embeddings.shape == (1, 5, 32)
    assert m.config["num_channels"] == 3 and m.config["pixel_mean"] == [0.485, 0.456, 0.406]
    assert m(torch.rand(2, 1, 32, 32)).shape == (2, 3)  # grey frames are repeated to the 3 channels


def test_mae_pretraining_folder_loads_the_encoder(tmp_path):
    from transformers import ViTMAEConfig, ViTMAEForPreTraining

    torch.manual_seed(5)
    cfg = ViTMAEConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=32,
        patch_size=16,
        num_channels=1,
        decoder_hidden_size=16,
        decoder_num_hidden_layers=1,
        decoder_num_attention_heads=2,
        decoder_intermediate_size=32,
    )
    mae = ViTMAEForPreTraining(cfg)
    mae.save_pretrained(tmp_path / "mae")
    m = create_model("tacvit_test", num_targets=3, pretrained=str(tmp_path / "mae"))
    assert torch.equal(
        m.encoder.model.layers[0].attention.q_proj.base_layer.weight, mae.vit.layers[0].attention.q_proj.weight
    )
    assert torch.equal(m.encoder.model.layernorm.weight, mae.vit.layernorm.weight)


def test_bad_pretrained_paths_name_what_was_expected(tmp_path):
    from transformers import ViTModel

    with pytest.raises(PretrainedError, match="no such folder.*config.json and model.safetensors"):
        create_model("tacvit_test", pretrained=str(tmp_path / "nope"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(PretrainedError, match="no config.json"):
        create_model("tacvit_test", pretrained=str(tmp_path / "empty"))
    vit = ViTModel(_vit_config(), add_pooling_layer=False)
    vit.save_pretrained(tmp_path / "bin")
    (tmp_path / "bin" / "model.safetensors").unlink()
    torch.save(vit.state_dict(), tmp_path / "bin" / "pytorch_model.bin")
    with pytest.raises(PretrainedError, match="pickle"):
        create_model("tacvit_test", pretrained=str(tmp_path / "bin"))
    vit.save_pretrained(tmp_path / "tiny")
    with pytest.raises(PretrainedError, match="hidden_size 192 here vs 32"):
        create_model("tacvit_ti16_128", pretrained=str(tmp_path / "tiny"))


def test_checkpoint_of_a_pretrained_model_never_reads_the_snapshot_again(tmp_path):
    import shutil

    from transformers import ViTModel

    ViTModel(_vit_config(), add_pooling_layer=False).save_pretrained(tmp_path / "snap")
    m = create_model("tacvit_test", num_targets=3, pretrained=str(tmp_path / "snap")).eval()
    meta = _meta(m, "tacvit_test", 32).model_copy(update={"pretrained": m.pretrained_from})
    out = save_checkpoint(m, meta, tmp_path / "ck")
    shutil.rmtree(tmp_path / "snap")
    loaded = load_model(out, read_manifest(out))
    assert read_manifest(out).pretrained.endswith("snap")
    x = torch.rand(2, 1, 32, 32)
    with torch.inference_mode():
        assert torch.equal(loaded(x), m(x))


# ---------------------------------------------------------------- predictor
def test_predictor_maps_frames_to_named_targets_in_units(tmp_path):
    torch.manual_seed(0)
    m = create_model("simple_cnn", num_targets=3, image_size=32)
    out = save_checkpoint(m, _meta(m, "simple_cnn", 32), tmp_path)
    p = Predictor.from_files(out / "model.safetensors", out / "manifest.json")
    assert p.target_names == ["z", "Rx", "Ry"] and p.units == {"z": "mm", "Rx": "deg", "Ry": "deg"}
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 2, (80, 90), dtype=np.uint8) * 255, rng.integers(0, 256, (60, 60, 3), dtype=np.uint8)]
    pred = p.predict(frames)
    assert pred.shape == (2, 3) and pred.dtype == np.float32
    # units: the normalised output passed through the target ranges
    with torch.inference_mode():
        norm = m.eval()(
            torch.from_numpy(np.stack([p.preprocess(f) for f in frames])).float().div(255).unsqueeze(1)
        ).numpy()
    np.testing.assert_allclose(pred, SPEC3.denormalise(norm), rtol=1e-6, atol=1e-5)
    dicts = p.to_dicts(pred)
    assert [set(d) for d in dicts] == [{"z", "Rx", "Ry"}] * 2
    p.warmup()
    with pytest.raises(ValueError, match="size"):
        p.preprocess(frames[0], {"size": 64})
    with pytest.raises(ValueError, match="uint8"):
        p.predict_processed(np.zeros((1, 16, 16), np.uint8))
    bf16 = Predictor(m, p.meta, precision="bf16").predict(frames)
    np.testing.assert_allclose(bf16, pred, atol=0.05 * 25)  # bf16 keeps ~3 significant digits
    assert p.embed_processed([p.preprocess(f) for f in frames]).shape == (2, 512)


def test_conv_stem_gives_the_patch_grid_and_survives_a_checkpoint(tmp_path):
    torch.manual_seed(3)
    m = create_model("tacvit_test", num_targets=3, image_size=32, patch_size=8, lora_r=0, stem="conv").eval()
    stem = m.encoder.embeddings.patch_embeddings.projection
    # log2(8) = 3 stride-2 stages then the 1x1 projection: a 32 px frame becomes the same 4x4 grid a patch stem gives.
    assert sum(isinstance(l, torch.nn.Conv2d) and l.stride == (2, 2) for l in stem) == 3
    x = torch.rand(2, 1, 32, 32)
    with torch.inference_mode():
        assert stem(x).shape == (2, 32, 4, 4)
        assert m(x).shape == (2, 3)
    out = save_checkpoint(m, _meta(m, "tacvit_test", 32), tmp_path)
    loaded = load_model(out / "model.safetensors", read_manifest(out))
    assert loaded.config["stem"] == "conv"
    with torch.inference_mode():
        assert torch.equal(loaded(x), m(x))
    with pytest.raises(ValueError, match="stem"):
        create_model("tacvit_test", stem="hybrid")
    with pytest.raises(ValueError, match="power-of-two"):
        create_model("tacvit_test", image_size=36, patch_size=12, stem="conv")


def test_a_checkpoint_written_before_stems_existed_still_loads_as_a_patch_stem(tmp_path):
    m = create_model("tacvit_test", num_targets=3, image_size=32, lora_r=0).eval()
    meta = _meta(m, "tacvit_test", 32)
    meta = meta.model_copy(update={"config": {k: v for k, v in meta.config.items() if k != "stem"}})
    out = save_checkpoint(m, meta, tmp_path)
    loaded = load_model(out / "model.safetensors", read_manifest(out))
    assert loaded.config["stem"] == "patch"


def test_flattened_token_head_reads_the_grid_in_order_and_survives_a_checkpoint(tmp_path):
    torch.manual_seed(4)
    m = create_model(
        "tacvit_test", num_targets=3, image_size=32, patch_size=8, lora_r=0, pooling="flatten", flatten_dim=4
    ).eval()
    x = torch.rand(2, 1, 32, 32)
    with torch.inference_mode():
        tokens = m.encoder(pixel_values=(x - 0.5) / 0.5).last_hidden_state[:, 1:]
        assert torch.allclose(m.features(x), m.head_proj(tokens).flatten(1))  # 16 tokens x 4 values, grid order
        assert m.features(x).shape == (2, 64) and torch.allclose(m(x), m.head(m.features(x)))
    assert {n for n in m.param_group("head")} >= {"head_proj.weight", "head_proj.bias"}
    out = save_checkpoint(m, _meta(m, "tacvit_test", 32), tmp_path)
    loaded = load_model(out / "model.safetensors", read_manifest(out))
    with torch.inference_mode():
        assert torch.equal(loaded(x), m(x))
    with pytest.raises(ValueError, match="flatten_dim"):
        create_model("tacvit_test", pooling="flatten", flatten_dim=0)
