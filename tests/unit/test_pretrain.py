"""tactile-pretrain: MAE pretraining writes an encoder folder TacViT loads; real test frames never leak in."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from training.experiments.splits import sensor_split
from training.pretrain import PretrainConfig, PretrainError, main, pretrain, real_frames

TINY_ARCH = {
    "patch_size": 8,
    "hidden_size": 32,
    "num_hidden_layers": 2,
    "num_attention_heads": 2,
    "intermediate_size": 64,
}
TINY_DECODER = {
    "decoder_hidden_size": 32,
    "decoder_num_hidden_layers": 1,
    "decoder_num_attention_heads": 2,
    "decoder_intermediate_size": 64,
}


def make_real_like_folder(root: Path, n: int, side: int = 32) -> Path:
    """A sensor folder in the Bristol layout whose frame i is recognisable: i+1 white pixels (binary frames)."""
    (root / "processed_images").mkdir(parents=True)
    with (root / "targets_images.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["sensor_image", "pose_z", "pose_Rx", "pose_Ry"])
        for i in range(n):
            img = np.zeros((side, side), np.uint8)
            img.reshape(-1)[: (i + 1) * 8] = 255  # at the pretraining size already, so the count survives
            cv2.imwrite(str(root / "processed_images" / f"image_{i}.png"), img)
            w.writerow([f"image_{i}.png", 1.0 + i * 0.01, 0.0, 0.0])
    return root


def tiny_cfg(out: Path, **kw) -> PretrainConfig:
    base = dict(
        out=out,
        size=32,
        sim_fingertips=3,
        frames_per_fingertip=4,
        epochs=2,
        batch_size=4,
        arch=dict(TINY_ARCH),
        decoder=dict(TINY_DECODER),
        progress=False,
        seed=0,
    )
    base.update(kw)
    return PretrainConfig(**base)


def test_pretrained_encoder_loads_into_tacvit(tmp_path):
    from tactile.models import create_model

    out = tmp_path / "enc"
    meta = pretrain(tiny_cfg(out))
    assert (out / "config.json").is_file() and (out / "model.safetensors").is_file()
    saved = json.loads((out / "tactile_pretrain.json").read_text())
    assert saved["frames"]["sim"] == 12 and saved["frames"]["real"] == 0
    assert len(meta["history"]) == 3 and all(np.isfinite(h["heldout_loss"]) for h in meta["history"])
    assert 0 < meta["mean_frame_loss"] < 1  # the trivial reconstruction the report compares against
    assert json.loads((out / "config.json").read_text())["num_channels"] == 1

    model = create_model("tacvit_test", pretrained=str(out), image_size=32, patch_size=8, num_targets=3, lora_r=0)
    assert model.pretrained_from == str(out.resolve())
    assert model.config["num_channels"] == 1
    # Every encoder tensor TacViT holds is the pretrained one (read back independently by transformers).
    from transformers import ViTModel

    enc = ViTModel.from_pretrained(str(out), local_files_only=True, add_pooling_layer=False)
    ours = model.encoder.state_dict()
    theirs = enc.state_dict()
    assert set(ours) == set(theirs)
    assert all(torch.equal(ours[k], theirs[k]) for k in theirs)
    fresh = create_model("tacvit_test", image_size=32, patch_size=8, num_targets=3, lora_r=0).encoder.state_dict()
    assert not torch.equal(fresh["layers.0.attention.q_proj.weight"], ours["layers.0.attention.q_proj.weight"])
    assert model(torch.rand(2, 1, 32, 32)).shape == (2, 3)


def test_real_test_split_is_excluded(tmp_path):
    folder = make_real_like_folder(tmp_path / "real_a", 24)
    cfg = tiny_cfg(
        tmp_path / "enc", sim_fingertips=0, real=[folder], split_seed=7, test_fraction=0.25, val_fraction=0.1
    )
    frames, used = real_frames(cfg)
    split = sensor_split(24, "real_a", 7, 0.25, 0.1)
    assert used["real_a"] == {
        "folder": str(folder),
        "frames": len(split.trainval),
        "test_frames_excluded": len(split.test),
    }
    # Frame i has a distinct white-pixel count: recover which frames came in, and check none is a test frame.
    counts = sorted(int((f > 127).sum()) for f in frames)
    from tactile.dataset import load_processed_frames, read_sensor_folder

    sf = read_sensor_folder(folder, targets=("z",), size=32)
    all_counts = [int((f > 127).sum()) for f in load_processed_frames(sf, sf.preprocess.with_overrides(size=32))]
    assert len(set(all_counts)) == 24
    assert counts == sorted(all_counts[i] for i in split.trainval)
    assert not set(counts) & {all_counts[i] for i in split.test}


def test_random_fingertips_never_the_excluded_hand(tmp_path, monkeypatch):
    from tactile.sim import hand_fingertips
    from training.experiments import simapi

    tip = hand_fingertips(1, seed=0)[0]
    hand = tmp_path / "hand" / tip.id
    hand.mkdir(parents=True)
    (hand / "sensor.json").write_text(tip.to_json())
    # Force the random stream to produce the hand's own fingertip: the check must refuse it.
    monkeypatch.setattr(
        simapi, "random_fingertip", lambda rng, spread=1.5, sensor_id="x": tip.model_copy(update={"id": sensor_id})
    )
    with pytest.raises(PretrainError, match="coincides"):
        pretrain(tiny_cfg(tmp_path / "enc", exclude=[hand]))
    assert not (tmp_path / "enc").exists()


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"mask_ratio": 1.0}, "mask-ratio"),
        ({"size": 36}, "multiple of the patch"),
        ({"epochs": 0}, "epochs"),
        ({"sim_fingertips": 0}, "no frames"),
        ({"real": [Path("/nonexistent/sensor")]}, "not a directory"),
    ],
)
def test_bad_arguments_are_clear_errors(tmp_path, kw, msg):
    with pytest.raises(PretrainError, match=msg):
        pretrain(tiny_cfg(tmp_path / "enc", **kw))


def test_cli_rejects_bad_arch_config_and_existing_out(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("sys.argv", ["tactile-pretrain", "--out", str(tmp_path / "e"), "--arch-config", "{not json"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 2
    assert "arch-config" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    monkeypatch.setattr("sys.argv", ["tactile-pretrain", "--out", str(tmp_path / "full")])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize("norm_pix", [False, True])
def test_baseline_targets_match_vitmae_loss(norm_pix):
    """The report's trivial baseline is computed on the very targets ViTMAE's loss uses: a decoder that outputs
    them exactly scores 0, and one that outputs 0 scores their mean square over the masked patches."""
    from transformers import ViTMAEConfig, ViTMAEForPreTraining
    from transformers.models.vit_mae.modeling_vit_mae import ViTMAEDecoderOutput

    from training.pretrain import _patch_targets

    rng = np.random.default_rng(0)
    frames = ((rng.random((3, 32, 32)) > 0.8) * 255).astype(np.uint8)
    frames[0, :16, :16] = 0  # all-black patches must stay finite when normalised
    cfg = ViTMAEConfig(
        image_size=32,
        patch_size=8,
        num_channels=1,
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        decoder_hidden_size=32,
        decoder_num_hidden_layers=1,
        decoder_num_attention_heads=2,
        decoder_intermediate_size=64,
        norm_pix_loss=norm_pix,
        mask_ratio=0.5,
    )
    model = ViTMAEForPreTraining(cfg).eval()
    ours = torch.from_numpy(_patch_targets(frames, 8, norm_pix)).float()
    assert np.isfinite(ours.numpy()).all()

    class Oracle(torch.nn.Module):
        def __init__(self, logits):
            super().__init__()
            self.logits = logits

        def forward(self, latent, ids_restore, interpolate_pos_encoding=False):
            return ViTMAEDecoderOutput(logits=self.logits)

    x = torch.from_numpy(frames).float().div(255).unsqueeze(1)
    noise = torch.rand(3, 16, generator=torch.Generator().manual_seed(0))
    model.decoder = Oracle(ours)
    exact = model(pixel_values=x, noise=noise)
    assert float(exact.loss) == pytest.approx(0.0, abs=1e-6)
    model.decoder = Oracle(torch.zeros_like(ours))
    zero = model(pixel_values=x, noise=noise)
    m = zero.mask.bool()
    assert float(zero.loss) == pytest.approx(float((ours**2).mean(-1)[m].mean()), rel=1e-5)
    assert float(zero.loss) > 0.1


def test_supervised_sim_pretraining_gives_a_checkpoint_training_starts_from(tmp_path):
    import numpy as np

    from tactile.dataset import merged_target_spec
    from tactile.sim.generate import generate
    from training.sim_pretrain import META_FILE, SimPretrainConfig, sim_pretrain
    from training.trainer import TrainConfig, fit, load_folders, make_parts

    cfg = SimPretrainConfig(
        arch="tacvit_test",
        model={"image_size": 32, "patch_size": 8, "lora_r": 0, "pooling": "flatten"},
        size=32,
        fingertips=3,
        frames_per_fingertip=6,
        epochs=1,
        batch_size=8,
        threads=1,
    )
    out = sim_pretrain(tmp_path / "simsup", cfg, progress=False)
    record = json.loads((out / META_FILE).read_text())
    assert record["frames"] == 18 and len(record["history"]) == 1 and (out / "model.safetensors").is_file()
    assert not (tmp_path / "simsup.partial").exists() and not (out / "corpus").exists()
    stamp = (out / "model.safetensors").stat().st_mtime_ns
    assert sim_pretrain(tmp_path / "simsup", cfg, progress=False) == out  # same settings: reused, not retrained
    assert (out / "model.safetensors").stat().st_mtime_ns == stamp
    # A task's training starts from it (the hand's fingertips are not among the pretraining's).
    generate(tmp_path / "hand", n_sensors=1, per_sensor=8, seed=0, overwrite=True, progress=False)
    fs = load_folders([tmp_path / "hand" / "sim_tip_0"], size=32)
    tr, va = make_parts(fs, 0.25, 0)
    r = fit(
        TrainConfig(
            arch="tacvit_test",
            model=dict(cfg.model),
            epochs=1,
            batch_size=8,
            progress=False,
            init_checkpoint=str(out),
            reference_frames=4,
        ),
        tr,
        va,
        merged_target_spec(fs),
        fs[0].preprocess,
    )
    assert r.meta.training["init_checkpoint"] == str(out.resolve())
    assert np.isfinite(r.history[0]["train_loss"])
