"""tactile-train and the training library: end to end on tiny procedurally drawn sensor folders."""

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tactile.checkpoint import read_manifest, read_weights, save_checkpoint
from tactile.dataset import TactileDataset, folder_fingerprint, merged_target_spec
from tactile.frames import read_frame_file
from tactile.models import create_model
from tactile.predictor import Predictor
from tactile.targets import masked_loss
from training.cli import main as train_main
from training.evaluate import evaluate
from training.trainer import (
    TrainConfig,
    TrainError,
    fit,
    load_folders,
    make_parts,
    parse_unfreeze,
)


def draw_tactip(z, rx, ry, size=64, shift=(0.0, 0.0)):
    """A binary TacTip-like frame: a disc of pins pushed outward around a contact point set by Rx/Ry, by z."""
    img = np.zeros((size, size), np.uint8)
    c = (size - 1) / 2
    cx, cy = c + ry / 25 * size * 0.2 + shift[0], c + rx / 25 * size * 0.2 + shift[1]
    step = size / 9
    for gy in np.arange(step, size - step / 2, step):
        for gx in np.arange(step, size - step / 2, step):
            if (gx - c) ** 2 + (gy - c) ** 2 > (size * 0.45) ** 2:
                continue
            dx, dy = gx - cx, gy - cy
            r = np.hypot(dx, dy) + 1e-6
            push = z * 0.9 * np.exp(-((r / (size * 0.3)) ** 2))
            cv2.circle(
                img,
                (int(round(gx + dx / r * push)), int(round(gy + dy / r * push))),
                max(1, int(size / 40 + z * 0.3)),
                255,
                -1,
            )
    return img


def make_sensor_folder(root, n=24, seed=0, forces=False, size=64, sensor_id=None):
    """A sensor folder in the Bristol layout: processed_images/, targets_images.csv, collect_params.json."""
    root = Path(root)
    (root / "processed_images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    cols = ["sensor_image", "pose_z", "pose_Rx", "pose_Ry"] + (["force_x", "force_y", "force_z"] if forces else [])
    rows = []
    for i in range(n):
        z, rx, ry = rng.uniform(1, 5), rng.uniform(-25, 25), rng.uniform(-25, 25)
        name = f"image_{i + 1}.png"
        cv2.imwrite(str(root / "processed_images" / name), draw_tactip(z, rx, ry, size))
        rows.append([name, z, rx, ry] + ([rx * 0.1, ry * 0.1, z * 2.0] if forces else []))
    with (root / "targets_images.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows(rows)
    collect = {"pose_llims": [0, 0, 1, -25, -25, 0], "pose_ulims": [0, 0, 5, 25, 25, 0]}
    if forces:
        collect.update(force_llims=[-3, -3, 0], force_ulims=[3, 3, 10])
    (root / "collect_params.json").write_text(json.dumps(collect))
    if sensor_id:
        (root / "sensor.json").write_text(json.dumps({"id": sensor_id}))
    return root


@pytest.fixture(scope="module")
def sensors(tmp_path_factory):
    base = tmp_path_factory.mktemp("sensors")
    return make_sensor_folder(base / "tip_a", n=24, seed=0), make_sensor_folder(
        base / "tip_f", n=24, seed=1, forces=True
    )


def _state_equal(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _fit(folders, epochs=2, **kw):
    fs = load_folders(folders, size=32)
    tr, va = make_parts(fs, 0.25, 0)
    spec = merged_target_spec(fs)
    cfg = TrainConfig(epochs=epochs, batch_size=8, progress=False, **kw)
    return fit(cfg, tr, va, spec, fs[0].preprocess), fs, tr, va, spec


# ---------------------------------------------------------------- end to end
def test_cli_trains_a_checkpoint_the_predictor_serves(sensors, tmp_path, capsys):
    tip_a, tip_f = sensors
    out = tmp_path / "ck"
    rc = train_main(
        [
            "--arch",
            "tacvit_test",
            "--data",
            str(tip_a),
            str(tip_f),
            "--out",
            str(out),
            "--epochs",
            "2",
            "--batch-size",
            "8",
            "--val-fraction",
            "0.25",
            "--no-progress",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "val MAE" in printed and "mm" in printed
    meta = read_manifest(out / "manifest.json")
    assert meta.arch == "tacvit_test" and meta.lora_merged and meta.pretrained is None
    assert meta.targets.names == ("z", "Rx", "Ry", "Fx", "Fy", "Fz")
    assert set(meta.metrics["val_mae"]) == set(meta.targets.names) and meta.metrics["val_frames"] == 12
    assert all(np.isfinite(v) and v > 0 for v in meta.metrics["val_mae"].values())
    assert meta.training["unfreeze"] == [["all", 0]] and meta.training["epochs_run"] == 2
    data = {Path(d["path"]).name: d for d in meta.provenance["data"]}
    assert data["tip_a"]["sha256"] == folder_fingerprint(tip_a) and data["tip_a"]["frames"] == 24
    assert meta.provenance["seed"] == 0 and meta.provenance["code_version"]
    assert meta.reference["dim"] == 32 and len(meta.reference["heldout_distances"]) == 12

    p = Predictor.from_files(out / "model.safetensors", out / "manifest.json")
    frames = [read_frame_file(tip_a / "processed_images" / f"image_{i}.png") for i in (1, 2, 3)]
    rows = p.to_dicts(p.predict(frames))
    assert len(rows) == 3 and all(set(r) == {"z", "Rx", "Ry", "Fx", "Fy", "Fz"} for r in rows)
    # the stored metric is what the predictor path gives on the same held-back frames
    fs = load_folders([tip_a, tip_f], size=32)
    _, va = make_parts(fs, 0.25, 0)
    ev = evaluate(p, TactileDataset(va, meta.targets, meta.preprocess))
    assert ev.mae == pytest.approx(meta.metrics["val_mae"], rel=1e-5)
    assert ev.errors.shape == (12, 6) and np.isnan(ev.errors[:6, 3:]).all()  # tip_a has no forces


def test_cli_publishes_to_the_store(sensors, tmp_path):
    store_mod = pytest.importorskip("model_store")
    tip_a, _ = sensors
    rc = train_main(
        [
            "--arch",
            "simple_cnn",
            "--size",
            "32",
            "--data",
            str(tip_a),
            "--publish",
            "cnn-tiny",
            "--store",
            str(tmp_path / "store"),
            "--out",
            str(tmp_path / "ck"),
            "--epochs",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    info = store_mod.ModelStore(tmp_path / "store").resolve("cnn-tiny:latest")
    p = Predictor.from_files(info.weights, info.manifest)
    assert p.meta.arch == "simple_cnn" and p.predict([np.zeros((64, 64), np.uint8)]).shape == (1, 3)
    # a parent the store holds (a version of the same name) passes the check made before training
    rc = train_main(
        [
            "--arch",
            "simple_cnn",
            "--size",
            "32",
            "--data",
            str(tip_a),
            "--publish",
            "cnn-tiny",
            "--parent",
            "1",
            "--alias",
            "candidate",
            "--store",
            str(tmp_path / "store"),
            "--out",
            str(tmp_path / "ck2"),
            "--epochs",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    info = store_mod.ModelStore(tmp_path / "store").resolve("cnn-tiny:candidate")
    assert info.version == "2" and info.manifest["parent"] == "cnn-tiny:1"


def test_cli_refuses_a_run_it_could_not_publish_before_training(sensors, tmp_path, capsys, monkeypatch):
    """--publish, --alias, --store and --parent are checked by the store's rules before any frame is read or epoch
    run: a wrong name costs nothing, where it used to cost the whole training run and then fail."""
    pytest.importorskip("model_store")
    import training.trainer

    def no_training(*a, **kw):
        raise AssertionError("training started")

    monkeypatch.setattr(training.trainer, "fit", no_training)
    monkeypatch.setattr(training.trainer, "load_folders", no_training)
    tip_a, _ = sensors
    store = tmp_path / "store"
    base = [
        "--arch",
        "simple_cnn",
        "--size",
        "32",
        "--data",
        str(tip_a),
        "--out",
        str(tmp_path / "ck"),
        "--no-progress",
    ]
    for extra, says in (
        (["--publish", "bad/name", "--store", str(store)], "invalid model name 'bad/name'"),
        (["--publish", "../up", "--store", str(store)], "invalid model name"),
        (["--publish", "x" * 65, "--store", str(store)], "1-64 characters"),
        (["--publish", "cnn", "--alias", "2", "--store", str(store)], "an alias cannot be a number"),
        (["--publish", "cnn", "--alias", "prod uction", "--store", str(store)], "invalid alias"),
        (["--publish", "cnn", "--store", str(store), "--parent", "other:3"], "--parent other:3"),
        (["--publish", "cnn", "--store", str(store), "--parent", "4"], "--parent 4"),
        (["--alias", "production"], "--alias only apply with --publish"),
        (["--store", str(store)], "--store only apply with --publish"),
    ):
        err = _cli_error(base + extra, capsys)
        assert says in err and err.count("\n") == 1, err
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    assert "--store" in _cli_error(base + ["--publish", "cnn", "--store", str(not_a_dir / "store")], capsys)
    assert not (tmp_path / "ck").exists()


def test_cli_with_an_invalid_publish_name_exits_at_once_in_a_real_process(sensors, tmp_path):
    import subprocess
    import sys

    tip_a, _ = sensors
    out = tmp_path / "ck"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "training.cli",
            "--arch",
            "simple_cnn",
            "--size",
            "32",
            "--data",
            str(tip_a),
            "--publish",
            "no/slashes",
            "--store",
            str(tmp_path / "store"),
            "--out",
            str(out),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.returncode == 2, proc.stderr
    assert "tactile-train: error: --publish: invalid model name 'no/slashes'" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and "epoch" not in proc.stderr and proc.stdout == ""
    assert not out.exists()  # nothing was trained or written


# ---------------------------------------------------------------- determinism and resume
def test_training_is_deterministic(sensors):
    a, *_ = _fit(list(sensors), arch="simple_cnn", model={"dropout": 0.2}, max_shift=2)
    b, *_ = _fit(list(sensors), arch="simple_cnn", model={"dropout": 0.2}, max_shift=2)
    assert _state_equal(a.model, b.model)
    assert a.meta.metrics["val_mae"] == b.meta.metrics["val_mae"]
    c, *_ = _fit(list(sensors), arch="simple_cnn", model={"dropout": 0.2}, max_shift=2, seed=1)
    assert not _state_equal(a.model, c.model)  # the seed matters, so the equality above means something


def test_two_epochs_give_the_losses_and_weights_recorded_at_b1a9b58(sensors):
    """What a seeded run computes, pinned: the values are those the trainer gave at commit b1a9b58 (2026-12-15, before
    fit() was split into train_one_epoch, validate, the resume-state functions and finalise), so a refactor of the
    loop that changes the order of random draws, the loss or the schedule fails here. Two CPU families' kernels give
    different float32 sums that two epochs amplify to ~2e-3, so b1a9b58's values on each are pinned (run there on
    both, 2026-12-15 and 2026-12-21); the tolerance allows float noise within a family, not a changed computation."""
    recorded_at_b1a9b58 = {
        "Intel Xeon (AVX-512, AMX)": (
            [0.3674759070078532, 0.28331879443592495],
            [0.43194505241182113, 0.449029803276062],
        ),
        "AMD EPYC (no AVX-512)": ([0.3675563467873467, 0.28379159834649825], [0.4319936964246962, 0.4479771123992073]),
    }
    # b1a9b58 trained NCHW; channels_last (the default since) sums in another order, see the test below
    res, *_ = _fit(list(sensors), arch="simple_cnn", model={"dropout": 0.2}, max_shift=2, channels_last=False)
    got = ([h["train_loss"] for h in res.history], [h["val_score"] for h in res.history])
    assert any(
        got[0] == pytest.approx(loss, rel=1e-4) and got[1] == pytest.approx(val, rel=1e-4)
        for loss, val in recorded_at_b1a9b58.values()
    ), f"{got} matches none of b1a9b58's {recorded_at_b1a9b58}"
    assert [h["lr"] for h in res.history] == [0.001, 0.001] and res.best_epoch == 1
    weight_sum = sum(float(v.double().abs().sum()) for v in res.model.state_dict().values())
    assert weight_sum == pytest.approx(11156.781718325428, rel=1e-5)


def test_a_cnn_trains_channels_last_and_computes_what_nchw_does(sensors, tmp_path):
    """The CNN trains NHWC by default (about 1.5-1.8x faster steps on CPU); the same seeded run NCHW gives the same
    losses and weights up to float rounding, and the checkpoint written is contiguous either way."""
    seen = []
    original = torch.nn.Conv2d.forward

    def record(self, x):
        seen.append(self.weight.is_contiguous(memory_format=torch.channels_last) and not self.weight.is_contiguous())
        return original(self, x)

    torch.nn.Conv2d.forward = record
    try:
        nhwc, *_ = _fit(list(sensors), arch="simple_cnn", model={"dropout": 0.2}, max_shift=2)
        during_nhwc, seen[:] = [s for s in seen], []
        nchw, *_ = _fit(list(sensors), arch="simple_cnn", model={"dropout": 0.2}, max_shift=2, channels_last=False)
    finally:
        torch.nn.Conv2d.forward = original
    assert during_nhwc and any(during_nhwc) and not any(seen)  # (the first conv's one-channel weight is in both)
    # The computation itself: one forward and backward of the same weights on the same batch, in either layout,
    # agree to float32 rounding.
    import copy

    x = torch.rand(8, 1, 32, 32, generator=torch.Generator().manual_seed(0))
    grads = []
    for fmt in (torch.contiguous_format, torch.channels_last):
        m = copy.deepcopy(nchw.model).to(memory_format=fmt).eval()
        out = m(x.contiguous(memory_format=fmt))
        out.square().mean().backward()
        grads.append((out.detach(), {n: p.grad.detach().contiguous() for n, p in m.named_parameters()}))
    torch.testing.assert_close(grads[1][0], grads[0][0], rtol=1e-5, atol=1e-6)
    for n, g in grads[0][1].items():
        torch.testing.assert_close(grads[1][1][n], g, rtol=1e-4, atol=1e-6)
    # Two epochs of training: the rounding apart compounds through the updates, by how much depends on the CPU's
    # kernels. Measured: 1.2e-4 (relative) on the AVX2 EPYC (2026-12-22), and on the AVX-512 EPYC (2026-12-24)
    # under 1e-3 after the first epoch and 5.5e-3 after the second; weights 8e-4 and 2.2e-3 apart (absolute).
    a = [h["train_loss"] for h in nhwc.history] + [h["val_score"] for h in nhwc.history]
    b = [h["train_loss"] for h in nchw.history] + [h["val_score"] for h in nchw.history]
    first = [0, len(nhwc.history)]  # the first epoch's training loss and validation score
    assert [a[i] for i in first] == pytest.approx([b[i] for i in first], rel=1e-3)
    assert a == pytest.approx(b, rel=1e-2) and a != b  # the same computation, summed in another order
    for k, v in nhwc.model.state_dict().items():
        torch.testing.assert_close(v, nchw.model.state_dict()[k], rtol=0.02, atol=5e-3)
    save_checkpoint(nhwc.model, nhwc.meta, tmp_path / "ck")
    assert all(t.is_contiguous() for t in read_weights(tmp_path / "ck").values())


def test_reseeding_the_dataset_repeats_its_augmentation(sensors):
    fs = load_folders(list(sensors), size=32)
    tr, _ = make_parts(fs, 0.25, 0)
    ds = TactileDataset(tr, merged_target_spec(fs), fs[0].preprocess, max_shift=3)
    ds.reseed(7)
    first = [ds[i][0] for i in range(8)]
    ds.reseed(7)
    assert all(torch.equal(a, ds[i][0]) for i, a in enumerate(first))
    ds.reseed(8)
    assert not all(torch.equal(a, ds[i][0]) for i, a in enumerate(first))


def test_the_dataset_turns_frames_with_their_labels_when_asked(sensors):
    """With ``max_rotate_deg`` every item is one of the frame's turned views, with its (Rx, Ry) and (Fx, Fy)
    turned by IMAGE_TURN_SIGN x the view's angle and z, Fz as they are; the middle view is the frame itself. A
    model with half of a pair, or a bad angle for training, is refused."""
    from tactile.dataset import DatasetError
    from tactile.preprocess import preprocess
    from tactile.targets import IMAGE_TURN_SIGN, TargetSpec, turn_in_plane

    fs = load_folders(list(sensors), size=32)
    tr, _ = make_parts(fs, 0.25, 0)
    spec = merged_target_spec(fs)
    plain = TactileDataset(tr, spec, fs[0].preprocess)
    ds = TactileDataset(tr, spec, fs[0].preprocess, max_rotate_deg=10.0, rotate_views=3, seed=1)
    assert ds.deltas == (-10.0, 0.0, 10.0) and np.array_equal(ds.images, plain.images)
    folder, idx = tr[0]
    first = folder.frame_paths[int(idx[0])]
    params = folder.preprocess.with_overrides(size=32)
    for k, d in enumerate(ds.deltas):  # each view is the frame read with its skin turned, labels turned to match
        assert np.array_equal(ds._views[k, 0], preprocess(read_frame_file(first), params.with_overrides(rotate_deg=d)))
        turned = spec.normalise(turn_in_plane(ds.values[:1], spec.names, IMAGE_TURN_SIGN * d))
        np.testing.assert_allclose(ds._view_targets[k, 0], np.nan_to_num(turned[0]), atol=1e-6)
    seen = set()
    for _ in range(30):
        x, y, m, _s = ds[0]
        k = [j for j in range(3) if torch.equal(x[0], torch.from_numpy(ds._views[j, 0]).float() / 255)]
        assert len(k) == 1 and torch.equal(y, torch.from_numpy(ds._view_targets[k[0], 0]))
        seen.add(k[0])
    assert seen == {0, 1, 2}
    z = spec.names.index("z")
    assert np.allclose(ds._view_targets[:, :, z], plain.targets[None, :, z])
    half = TargetSpec(names=("z", "Rx"), ranges={"z": (0.0, 5.0), "Rx": (-25.0, 25.0)})
    with pytest.raises(DatasetError, match="half of an in-plane pair"):
        TactileDataset(tr, half, fs[0].preprocess, max_rotate_deg=5.0)
    for bad in ({"max_rotate_deg": -1.0}, {"max_rotate_deg": float("nan")}, {"max_rotate_deg": 5.0, "rotate_views": 2}):
        with pytest.raises(TrainError, match="rotate"):
            _fit(list(sensors), epochs=1, **bad)


def test_resume_continues_exactly(sensors, tmp_path):
    fs = load_folders(list(sensors), size=32)
    tr, va = make_parts(fs, 0.25, 0)
    spec = merged_target_spec(fs)

    def cfg(epochs, out=None):
        return TrainConfig(
            arch="tacvit_test",
            epochs=epochs,
            batch_size=8,
            progress=False,
            out_dir=out,
            model={"dropout": 0.1},
            max_shift=2,
            merge_lora=False,
        )

    straight = fit(cfg(3), tr, va, spec, fs[0].preprocess)
    fit(cfg(2, str(tmp_path)), tr, va, spec, fs[0].preprocess)
    state = json.loads((tmp_path / "resume" / "state.json").read_text())
    assert state["epoch"] == 2 and (tmp_path / "resume" / state["tensors"]).is_file()
    assert not list((tmp_path / "resume").glob("*.pt*")) and not list((tmp_path / "resume").glob("*.pkl"))
    resumed = fit(cfg(3, str(tmp_path)), tr, va, spec, fs[0].preprocess, resume_from=tmp_path)
    assert _state_equal(straight.model, resumed.model)
    assert [h["val_score"] for h in resumed.history] == [h["val_score"] for h in straight.history]


def test_warmup_then_cosine_schedule_and_its_exact_resume(sensors, tmp_path):
    """Warm-up ramps the LR from 1% to the base over its epochs, the cosine then anneals it to 1%; a resumed run
    (the composite scheduler's state, gradient clipping) ends bit-identical to the straight one."""
    fs = load_folders(list(sensors), size=32)
    tr, va = make_parts(fs, 0.25, 0)
    spec = merged_target_spec(fs)

    def cfg(epochs, out=None):
        return TrainConfig(
            arch="tacvit_test",
            epochs=epochs,
            batch_size=8,
            progress=False,
            out_dir=out,
            lr=1e-3,
            lr_schedule="cosine",
            warmup_epochs=1,
            grad_clip=0.5,
            patience=10,
            merge_lora=False,
        )

    straight = fit(cfg(4), tr, va, spec, fs[0].preprocess)
    lrs = [h["lr"] for h in straight.history]
    assert lrs[0] == pytest.approx(1e-3, rel=1e-6)  # the ramp ends with the first epoch
    assert lrs[1] < lrs[0] and lrs[-1] == pytest.approx(1e-5, rel=1e-3)  # annealed to 1 % by the last step

    class Crash(Exception):
        pass

    def crash_after_two(rec):
        if rec["epoch"] == 2:
            raise Crash

    with pytest.raises(Crash):  # the same 4-epoch run, killed after its second epoch's state was written
        fit(cfg(4, str(tmp_path)), tr, va, spec, fs[0].preprocess, on_epoch=crash_after_two)
    resumed = fit(cfg(4, str(tmp_path)), tr, va, spec, fs[0].preprocess, resume_from=tmp_path)
    assert _state_equal(straight.model, resumed.model)
    assert [h["lr"] for h in resumed.history] == lrs
    with pytest.raises(TrainError, match="cosine"):
        fit(TrainConfig(arch="tacvit_test", epochs=1, warmup_epochs=1, progress=False), tr, va, spec, fs[0].preprocess)


def test_cli_resume(sensors, tmp_path):
    tip_a, _ = sensors
    out = tmp_path / "run"
    assert (
        train_main(
            [
                "--arch",
                "simple_cnn",
                "--size",
                "32",
                "--data",
                str(tip_a),
                "--out",
                str(out),
                "--epochs",
                "3",
                "--lr-schedule",
                "cosine",
                "--time-limit",
                "0",
                "--no-progress",
            ]
        )
        == 0
    )
    assert read_manifest(out).training["stop_reason"] == "time_limit" and read_manifest(out).training["epochs_run"] == 1
    assert train_main(["--resume", str(out), "--epochs", "3", "--no-progress"]) == 0
    meta = read_manifest(out)
    assert meta.training["epochs_run"] == 3 and meta.provenance["resumed_from"] == str(out.resolve())
    lrs = [h["lr"] for h in meta.training["history"]]
    assert lrs[0] > lrs[1] > lrs[2] > 0  # the cosine annealing carried on across the resume


# ---------------------------------------------------------------- loss, schedule
def test_masked_targets_get_no_gradient(sensors):
    model = create_model("simple_cnn", num_targets=6, image_size=32)
    x = torch.rand(4, 1, 32, 32)
    y = torch.rand(4, 6) * 2 - 1
    mask = torch.tensor([[1, 1, 1, 0, 0, 0]] * 4, dtype=torch.float32)  # a folder without forces
    loss = masked_loss(model(x), y, mask)
    loss.backward()
    g = model.out.weight.grad
    assert torch.isfinite(loss) and g[:3].abs().sum() > 0 and torch.equal(g[3:], torch.zeros_like(g[3:]))
    assert torch.equal(model.out.bias.grad[3:], torch.zeros(3))
    # a whole run over a folder without forces and one with them stays finite
    res, *_ = _fit(list(sensors), epochs=1, arch="simple_cnn")
    assert all(np.isfinite(h["train_loss"]) for h in res.history)
    assert set(res.meta.metrics["val_mae"]) == {"z", "Rx", "Ry", "Fx", "Fy", "Fz"}


def test_the_l1_loss_is_the_masked_mae_and_reaches_the_training(sensors):
    pred = torch.tensor([[0.5, -0.2, 0.9], [0.0, 0.4, -1.0]], requires_grad=True)
    y = torch.tensor([[0.1, 0.3, 0.0], [0.0, -0.6, 5.0]])
    mask = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]])  # the third target unlabelled
    loss = masked_loss(pred, y, mask, "l1")
    assert loss.item() == pytest.approx((0.4 + 0.5 + 0.0 + 1.0) / 4)
    loss.backward()
    assert torch.equal(pred.grad[:, 2], torch.zeros(2))  # no gradient from the unlabelled target
    assert torch.allclose(pred.grad[0, :2], torch.tensor([0.25, -0.25]))  # sign(error) / labelled entries
    assert masked_loss(pred, y, mask).item() == pytest.approx((0.16 + 0.25 + 0.0 + 1.0) / 4)  # mse by default
    with pytest.raises(ValueError, match="huber"):
        masked_loss(pred, y, mask, "huber")
    res, fs, tr, va, spec = _fit(list(sensors), epochs=1, arch="simple_cnn", loss="l1")
    assert res.meta.training["loss"] == "l1" and np.isfinite(res.history[0]["train_loss"])
    mse, *_ = _fit(list(sensors), epochs=1, arch="simple_cnn")
    assert mse.meta.training["loss"] == "mse" and mse.history[0]["train_loss"] != res.history[0]["train_loss"]
    with pytest.raises(TrainError, match="loss"):
        fit(TrainConfig(loss="huber", epochs=1, progress=False), tr, va, spec, fs[0].preprocess)


def test_unfreeze_schedule_for_a_pretrained_tacvit(sensors, tmp_path):
    from transformers import ViTConfig, ViTModel

    cfg = ViTConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=32,
        patch_size=16,
        num_channels=1,
    )
    torch.manual_seed(0)
    vit = ViTModel(cfg, add_pooling_layer=False)
    vit.save_pretrained(tmp_path / "snap")
    res, *_ = _fit(
        list(sensors),
        epochs=3,
        arch="tacvit_test",
        pretrained=str(tmp_path / "snap"),
        unfreeze="head:0,lora:1,blocks1:2",
        merge_lora=False,
        patience=5,
        out_dir=str(tmp_path / "run"),
    )
    assert res.meta.pretrained == str((tmp_path / "snap").resolve())
    assert [h["groups"] for h in res.history] == [["head"], ["head", "lora"], ["head", "lora", "blocks1"]]
    # the last epoch's weights (the resume state; the returned model is the best epoch's)
    from training.trainer import read_resume_state

    _, tensors = read_resume_state(tmp_path / "run")
    last = {k[len("model.encoder.model.") :]: v for k, v in tensors.items() if k.startswith("model.encoder.model.")}
    # block 0 and the embeddings were never unfrozen: still the snapshot's weights; block 1 and LoRA trained
    assert torch.equal(last["layers.0.attention.q_proj.base_layer.weight"], vit.layers[0].attention.q_proj.weight)
    assert torch.equal(
        last["embeddings.patch_embeddings.projection.weight"], vit.embeddings.patch_embeddings.projection.weight
    )
    assert not torch.equal(last["layers.1.mlp.fc1.weight"], vit.layers[1].mlp.fc1.weight)
    assert last["layers.0.attention.q_proj.lora_B.default.weight"].abs().sum() > 0
    assert res.meta.training["unfreeze"] == [["head", 0], ["lora", 1], ["blocks1", 2]]
    with pytest.raises(TrainError, match="epoch 0"):
        parse_unfreeze("lora:1,all:3")
    with pytest.raises(TrainError):
        _fit(list(sensors), epochs=1, arch="simple_cnn", unfreeze="head:0,lora:1")


# ---------------------------------------------------------------- clear errors
def _cli_error(args, capsys):
    rc = train_main(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and "error:" in err
    return err


def test_cli_errors_are_one_line_and_exit_2(sensors, tmp_path, capsys):
    tip_a, _ = sensors
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no targets" in _cli_error(
        ["--arch", "simple_cnn", "--data", str(empty), "--out", str(tmp_path / "o")], capsys
    )

    nolabels = tmp_path / "nolabels"
    (nolabels / "processed_images").mkdir(parents=True)
    (nolabels / "targets_images.csv").write_text("sensor_image,object_label\nimage_1.png,surface\n")
    assert "none of the target columns" in _cli_error(
        ["--arch", "simple_cnn", "--data", str(nolabels), "--out", str(tmp_path / "o")], capsys
    )

    broken = make_sensor_folder(tmp_path / "broken", n=4)
    (broken / "processed_images" / "image_3.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    assert "image_3.png" in _cli_error(
        ["--arch", "simple_cnn", "--data", str(broken), "--out", str(tmp_path / "o"), "--no-progress"], capsys
    )

    assert "Q" in _cli_error(
        ["--arch", "simple_cnn", "--data", str(tip_a), "--out", str(tmp_path / "o"), "--targets", "z,Q"], capsys
    )
    assert "config.json" in _cli_error(
        [
            "--arch",
            "tacvit_test",
            "--data",
            str(tip_a),
            "--out",
            str(tmp_path / "o"),
            "--pretrained",
            str(tmp_path / "missing"),
        ],
        capsys,
    )
    assert "unfreeze" in _cli_error(
        [
            "--arch",
            "simple_cnn",
            "--size",
            "32",
            "--data",
            str(tip_a),
            "--out",
            str(tmp_path / "o"),
            "--unfreeze",
            "lora:0",
            "--no-progress",
        ],
        capsys,
    )
    assert "resume" in _cli_error(["--resume", str(tmp_path / "never")], capsys)
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert "--out" in _cli_error(
        ["--arch", "simple_cnn", "--size", "32", "--data", str(tip_a), "--out", str(a_file / "ck"), "--no-progress"],
        capsys,
    )
    assert "--pool applies to the CNN" in _cli_error(
        ["--arch", "tacvit_test", "--data", str(tip_a), "--out", str(tmp_path / "o"), "--pool", "blurmax"], capsys
    )
    assert "patch size" in _cli_error(
        ["--arch", "tacvit_test", "--size", "40", "--data", str(tip_a), "--out", str(tmp_path / "o"), "--no-progress"],
        capsys,
    )


def test_help_lists_the_architectures(capsys):
    with pytest.raises(SystemExit) as e:
        train_main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in ("simple_cnn", "tacvit_b16_224", "tacvit_s16_128", "tacvit_ti16_128", "tacvit_test"):
        assert name in out


# ---------------------------------------------------------------- distribution shift
def test_shift_score_flags_frames_unlike_the_training_sensor(tmp_path):
    # enough held-out frames (60) for the calibration to mean something
    tip = make_sensor_folder(tmp_path / "tip", n=120, seed=3, size=32)
    fs = load_folders([tip], size=32)
    tr, va = make_parts(fs, 0.5, 0)
    res = fit(
        TrainConfig(arch="tacvit_test", epochs=2, batch_size=16, progress=False),
        tr,
        va,
        merged_target_spec(fs),
        fs[0].preprocess,
    )
    assert res.meta.reference["heldout_source"] == "val" and len(res.meta.reference["heldout_distances"]) == 60
    p = Predictor(res.model, res.meta)
    rng = np.random.default_rng(7)
    fresh = np.stack(
        [
            p.preprocess(draw_tactip(rng.uniform(1, 5), rng.uniform(-25, 25), rng.uniform(-25, 25), size=32))
            for _ in range(12)
        ]
    )
    same = p.shift_score(fresh)
    inv = p.shift_score(255 - fresh)
    rnd = p.shift_score((rng.random(fresh.shape) > 0.5).astype(np.uint8) * 255)
    assert same["level"] == "in-distribution", same
    assert 0.7 < same["score"] < same["details"]["thresholds"]["shifted"]
    for other in (inv, rnd):
        assert other["level"] == "far", other
        assert other["score"] > 1.5 * same["score"]
    assert inv["details"]["white_fraction"]["z"] > 5
    # calibration: the threshold is the 99th percentile of held-out batches of the tabulated size at or above n
    assert same["details"]["method"] == "mean-embedding"
    assert same["details"]["thresholds"]["shifted"] == res.meta.reference["mean_embedding_null"]["16"]
    # A reference written before that table scores the old way: mean frame distance, bootstrap thresholds of the
    # same size, which tighten with more frames.
    old = Predictor(
        res.model,
        res.meta.model_copy(
            update={"reference": {k: v for k, v in res.meta.reference.items() if k != "mean_embedding_null"}}
        ),
    )
    assert old.shift_score(fresh)["details"]["method"].startswith("mean-distance")
    assert (
        old.shift_score(fresh[:1])["details"]["thresholds"]["shifted"]
        > old.shift_score(fresh)["details"]["thresholds"]["shifted"]
    )


def test_device_option_refuses_what_this_machine_lacks_and_cpu_is_the_default(tmp_path):
    """The paper profile trains on a GPU via cfg.device; asking for one that is not there is a clear error."""
    import torch

    from training.trainer import TrainConfig, TrainError, fit

    assert TrainConfig(arch="simple_cnn").device == "cpu"
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU; the refusal cannot be checked here")
    with pytest.raises(TrainError, match="no CUDA GPU"):
        fit(TrainConfig(arch="simple_cnn", device="cuda"), [], [], None, None)
    with pytest.raises(TrainError, match="device"):
        fit(TrainConfig(arch="simple_cnn", device="tpu"), [], [], None, None)


def _fit_tilt(tmp_path, **model):
    """tacvit_test from scratch on 64 frames whose tilt moves the contact point, with the CPU recipe's settings."""
    folder = tmp_path / "tip_tilt"
    if not folder.is_dir():
        make_sensor_folder(folder, n=64, seed=3)
    fs = load_folders([folder], targets=("z", "Rx", "Ry"), size=32)
    parts = [(fs[0], np.arange(64))]
    spec = merged_target_spec(fs)
    cfg = TrainConfig(
        arch="tacvit_test",
        model={"patch_size": 8, "lora_r": 0, **model},
        epochs=40,
        batch_size=16,
        lr=1e-3,
        lr_schedule="cosine",
        warmup_epochs=2,
        grad_clip=1.0,
        weight_decay=0.05,
        max_shift=0,
        patience=40,
        progress=False,
        threads=1,
        reference_frames=16,
    )
    r = fit(cfg, parts, parts, spec, fs[0].preprocess)
    ds = TactileDataset(parts, spec, r.meta.preprocess)
    mae = evaluate(Predictor(r.model, r.meta), ds).mae
    constant = {n: float(np.abs(ds.values[:, j] - ds.values[:, j].mean()).mean()) for j, n in enumerate(spec.names)}
    return mae, constant


def test_a_tiny_tacvit_from_scratch_fits_the_tilt_of_64_frames(tmp_path):
    # A TacViT whose head read the mean (or CLS) token sat near the constant predictor on tilt (this set-up, measured:
    # mean pooling 0.58 / 0.78 of the constant's MAE on Rx / Ry). Tilt is *where* the pins move; the
    # flattened token grid keeps that layout for the head (0.11 / 0.09 with the conv stem, 0.14 / 0.14 without).
    mae, constant = _fit_tilt(tmp_path, pooling="flatten", stem="conv")
    for name in ("Rx", "Ry"):
        assert mae[name] < 0.3 * constant[name], (name, mae[name], constant[name])


def test_training_can_start_from_a_tactile_checkpoint_and_refuses_another_config(sensors, tmp_path):
    from tactile.checkpoint import save_checkpoint

    first, *_ = _fit([sensors[1]], epochs=1, arch="simple_cnn", model={"filters": 4, "fc_units": 16})
    ckpt = save_checkpoint(first.model, first.meta, tmp_path / "init")
    # lr ~ 0: the second run's learnt weights are the first run's (batch-norm running statistics still move).
    again, *_ = _fit(
        [sensors[1]],
        epochs=1,
        arch="simple_cnn",
        model={"filters": 4, "fc_units": 16},
        lr=1e-12,
        init_checkpoint=str(ckpt),
    )
    theirs = dict(first.model.named_parameters())
    for name, p in again.model.named_parameters():
        assert torch.allclose(p, theirs[name], atol=1e-6), name
    assert again.meta.training["init_checkpoint"] == str(ckpt.resolve())
    with pytest.raises(TrainError, match="another model config"):
        _fit([sensors[1]], epochs=1, arch="simple_cnn", model={"filters": 8, "fc_units": 16}, init_checkpoint=str(ckpt))
    with pytest.raises(TrainError, match="not a simple_cnn_lite"):
        _fit([sensors[1]], epochs=1, arch="simple_cnn_lite", init_checkpoint=str(ckpt))
