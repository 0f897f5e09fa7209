"""Calibration of a new fingertip: the core engine and adapter format, the store's adapter chain, the service's jobs
through the real app (worker processes included) and tactile-calibrate."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time

import numpy as np
import pytest
import torch

from model_store import ModelStore, SensorRecord
from model_store.calibrations import CalibrationJobs
from model_store.errors import ConflictError
from support import AUTH, make_checkpoint, make_settings, running, wait_for
from support import frames as tip_frames
from tactile.calibration import (
    ENV_TEST_HOLD,
    MIN_IMPROVEMENT,
    CalibrationError,
    CalibrationOptions,
    adapt_model,
    calibrate_sensor,
    load_version,
    merge_adapter,
    parse_targets_csv,
    prepare_set,
)
from tactile.checkpoint import load_model, read_manifest
from tactile.frames import decode_frame
from tactile.predictor import Predictor

pytestmark = pytest.mark.usefixtures("no_tactile_env")


@pytest.fixture(autouse=True)
def one_torch_thread():
    """What the calibration worker uses; on a busy 2-core box two threads make the small fits several times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


COLUMNS = {"z": "pose_z", "Rx": "pose_Rx", "Ry": "pose_Ry", "Fx": "force_x", "Fy": "force_y", "Fz": "force_z"}


def _csv(names, values: np.ndarray, targets=("z", "Rx", "Ry", "Fx", "Fy", "Fz")) -> bytes:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["sensor_image", *[COLUMNS[t] for t in targets]])
    for n, v in zip(names, values):
        w.writerow([n, *[f"{x:.6f}" for x in v]])
    return out.getvalue().encode()


def _parent_outputs(store: ModelStore, ref: str, frames: list[bytes]) -> np.ndarray:
    info = store.resolve(ref)
    p = Predictor.from_files(store.weights_bytes(info.name, info.version), info.manifest)
    return p.predict([decode_frame(f) for f in frames])


def _upload(n: int, store: ModelStore, ref: str = "default", seed: int = 3, kind: str = "learnable"):
    """n frames + labels. learnable: a linear map of the parent's own outputs (an affine adapter fits it);
    exact: the parent's outputs themselves (nothing can do better)."""
    fr = tip_frames(n, seed=seed)
    names = [f"image_{i}.png" for i in range(n)]
    pred = _parent_outputs(store, ref, fr)
    meta = read_manifest(store.resolve(ref).manifest)
    lo = np.array([meta.targets.ranges[t][0] for t in meta.targets.names])
    hi = np.array([meta.targets.ranges[t][1] for t in meta.targets.names])
    if kind == "learnable":
        norm = meta.targets.normalise(pred)
        norm = (norm - norm.mean(0)) / (norm.std(0) + 1e-9) * 0.3 + 0.1  # spread the labels over the range
        labels = meta.targets.denormalise(np.clip(norm, -0.9, 0.9))
    else:
        labels = np.clip(pred, lo, hi)
    return names, fr, labels


def _files(csv_bytes: bytes, names, fr):
    return [("targets", ("targets.csv", csv_bytes, "text/csv"))] + [
        ("frames", (n, f, "image/png")) for n, f in zip(names, fr)
    ]


# ------------------------------------------------------------------------------------------------ core


def test_csv_and_frames_are_checked_row_by_row(tmp_path):
    ckpt = make_checkpoint(tmp_path / "c", size=32)
    meta = read_manifest(ckpt)
    names = ["a.png", "b.png", "c.png"]
    good = np.array([[1.0, 0, 0, 0, 0, 1.0]] * 3)
    cal = parse_targets_csv(_csv(names, good), meta.targets)
    assert cal.names == names and cal.labelled == meta.targets.names
    bad = good.copy()
    bad[1, 0] = 40.0  # z in [0, 5] mm (+25 %): 40 is a unit error
    with pytest.raises(CalibrationError, match=r"row 2 \(b.png\): pose_z = 40 mm is outside"):
        parse_targets_csv(_csv(names, bad), meta.targets)
    with pytest.raises(CalibrationError, match="row 3 .* not a number"):
        parse_targets_csv(_csv(names, good).replace(b"c.png,1.000000", b"c.png,x"), meta.targets)
    with pytest.raises(CalibrationError, match="no 'sensor_image' column"):
        parse_targets_csv(b"image,pose_z\na.png,1\n", meta.targets)
    fr = dict(zip(names, tip_frames(3)))
    with pytest.raises(CalibrationError, match="row 2 names frame 'b.png', which was not uploaded"):
        prepare_set(_csv(names, good), {k: v for k, v in fr.items() if k != "b.png"}, meta, min_frames=2)
    with pytest.raises(CalibrationError, match="frame 'd.png' was uploaded but no row"):
        prepare_set(_csv(names, good), {**fr, "d.png": fr["a.png"]}, meta, min_frames=2)
    with pytest.raises(CalibrationError, match="3 labelled frames; a calibration needs at least 10"):
        prepare_set(_csv(names, good), fr, meta, min_frames=10)
    with pytest.raises(CalibrationError, match="frame 'c.png' .*row 3"):
        prepare_set(_csv(names, good), {**fr, "c.png": b"not a png"}, meta, min_frames=2)
    assert prepare_set(_csv(names, good), fr, meta, min_frames=2).images.shape == (3, 32, 32)


@pytest.mark.parametrize(
    "arch, lora",
    [
        ("tacvit_test", {"r": 4, "alpha": 8}),
        ("simple_cnn", {"r": 4, "alpha": 8, "module": "fc", "targets": ["1", "4"]}),
    ],
)
def test_fresh_lora_adapter_is_a_noop_and_merged_matches_unmerged(tmp_path, arch, lora):
    ckpt = make_checkpoint(tmp_path / "m", arch=arch, size=32)
    meta = read_manifest(ckpt)
    x = torch.rand(4, 1, 32, 32)
    base = load_model(ckpt / "model.safetensors", meta)
    with torch.no_grad():
        ref = base(x)
    cfg = {"format": 1, "kind": "lora", "lora": lora, "head": False, "affine": False}
    fresh = adapt_model(
        load_model(ckpt / "model.safetensors", meta),
        meta.arch,
        cfg,
        _lora_tensors(meta, ckpt, cfg, zero_b=True),
        merged=False,
    )
    with torch.no_grad():
        assert torch.equal(fresh(x), ref)  # lora_B = 0: the adapter adds exactly nothing
    tensors = _lora_tensors(meta, ckpt, cfg, zero_b=False)
    unmerged = adapt_model(load_model(ckpt / "model.safetensors", meta), meta.arch, cfg, tensors, merged=False)
    peft_merged = merge_adapter(
        adapt_model(load_model(ckpt / "model.safetensors", meta), meta.arch, cfg, tensors, merged=False)
    )
    merged = adapt_model(load_model(ckpt / "model.safetensors", meta), meta.arch, cfg, tensors)  # what serving loads
    with torch.no_grad():
        a, b, c = unmerged(x), peft_merged(x), merged(x)
    assert "lora" in " ".join(n for n, _ in unmerged.named_parameters())
    assert (a - ref).abs().max() > 1e-3  # the adapter really changes the output...
    torch.testing.assert_close(b, a, rtol=0, atol=1e-4)  # ...and peft's merge keeps it...
    torch.testing.assert_close(c, a, rtol=0, atol=1e-4)  # ...and so does the direct fold, without peft modules
    for m in (peft_merged, merged):
        assert "lora" not in " ".join(n for n, _ in m.named_parameters())


def _lora_tensors(meta, ckpt, cfg, zero_b: bool) -> dict:
    from tactile.calibration import _inject_lora

    m = load_model(ckpt / "model.safetensors", meta)
    _inject_lora(m, cfg["lora"])
    g = torch.Generator().manual_seed(0)
    out = {}
    for n, p in getattr(m, cfg["lora"].get("module", "encoder")).named_parameters():
        if "lora_" in n:
            out[f"lora.{n}"] = (
                torch.zeros_like(p) if (zero_b and "lora_B" in n) else torch.randn(p.shape, generator=g) * 0.3
            )
    return out


def test_cnn_affine_adapter_folds_into_the_output_layer(tmp_path):
    ckpt = make_checkpoint(tmp_path / "cnn", arch="simple_cnn", size=32)
    meta = read_manifest(ckpt)
    x = torch.rand(5, 1, 32, 32)
    base = load_model(ckpt / "model.safetensors", meta)
    W, b = torch.randn(6, 6), torch.randn(6)
    cfg = {"format": 1, "kind": "cnn", "affine": True}
    adapted = adapt_model(
        load_model(ckpt / "model.safetensors", meta), meta.arch, cfg, {"affine.weight": W, "affine.bias": b}
    )
    with torch.no_grad():
        torch.testing.assert_close(adapted(x), base(x) @ W.T + b, rtol=1e-5, atol=1e-5)
    with pytest.raises(CalibrationError, match="does not use"):
        adapt_model(
            load_model(ckpt / "model.safetensors", meta),
            meta.arch,
            cfg,
            {"affine.weight": W, "affine.bias": b, "stray": b},
        )


# ------------------------------------------------------------------------------------------------ store chain


def _store_with_parent(tmp_path, **config) -> ModelStore:
    from tactile.checkpoint import validate_checkpoint

    store = ModelStore(tmp_path / "store")
    ckpt = make_checkpoint(tmp_path / "parent", size=32, **config)
    store.publish(
        "base",
        ckpt / "model.safetensors",
        json.loads((ckpt / "manifest.json").read_text()),
        validate=validate_checkpoint,
    )
    store.put_sensor(SensorRecord(id="tip", model="base"))
    return store


def test_a_fine_tune_cut_by_its_time_share_shortens_its_schedule_and_still_anneals(tmp_path):
    """A CNN fine-tune that cannot afford its planned epochs plans fewer once the first ones show their cost, so
    its cosine schedule still reaches its end (a fit stopped mid-schedule would keep a high learning rate)."""
    from tactile.calibration import CalibrationOptions, _fit_cnn_gd, _Progress

    ckpt = make_checkpoint(tmp_path / "p", size=32)
    meta = read_manifest(ckpt)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 2, (24, 32, 32), dtype=np.uint8) * 255
    Y = rng.uniform(-0.5, 0.5, (24, len(meta.targets.names)))
    stages: list[str] = []
    progress = _Progress(lambda f, eta, stage: stages.append(stage), None, 600.0)

    def fit(seconds: float, epochs: int) -> dict:
        stages.clear()
        cfg, _ = _fit_cnn_gd(
            lambda: load_model(ckpt / "model.safetensors", meta),
            meta,
            images,
            Y,
            CalibrationOptions(gd_epochs=epochs, gd_frame_passes=10**9),
            progress,
            0.0,
            1.0,
            seconds,
        )
        return cfg

    uncut = fit(600.0, 3)
    assert uncut["epochs"] == 3 and stages[-1] == "fine-tuning epoch 3/3"
    t0 = time.monotonic()
    cut = fit(1.0, 100_000)
    assert time.monotonic() - t0 < 30
    assert 1 <= cut["epochs"] < 100_000
    # The last epoch run is the last one planned: the schedule was shortened to fit, not abandoned part-way.
    assert stages[-1] == f"fine-tuning epoch {cut['epochs']}/{cut['epochs']}", stages[-3:]


def test_the_fine_tune_shifts_its_frames_when_asked(tmp_path):
    """With ``gd_max_shift`` each fine-tuning frame is moved by its own random whole-pixel offset (zero fill); the
    adapter's config records the shift it was fitted with."""
    from tactile.calibration import (
        CalibrationOptions,
        _fit_cnn_gd,
        _last_linear,
        _Progress,
        shift_frames,
    )

    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(0.1, 1.0, (64, 1, 12, 12)).astype(np.float32))
    out = shift_frames(x, 2, torch.Generator().manual_seed(0))
    assert out.shape == x.shape
    padded = torch.nn.functional.pad(x, (2, 2, 2, 2))
    offsets = []
    for i in range(len(x)):
        found = [
            (oy, ox)
            for oy in range(5)
            for ox in range(5)
            if torch.equal(out[i], padded[i, :, oy : oy + 12, ox : ox + 12])
        ]
        assert len(found) == 1, i  # a translation of its own frame by at most 2 px, nothing else
        offsets.append(found[0])
    assert len(set(offsets)) > 10  # each frame its own offset, not one for the batch
    assert shift_frames(x, 0, None) is x

    ckpt = make_checkpoint(tmp_path / "p", size=32)
    meta = read_manifest(ckpt)
    images = rng.integers(0, 2, (24, 32, 32), dtype=np.uint8) * 255
    Y = rng.uniform(-0.5, 0.5, (24, len(meta.targets.names)))
    progress = _Progress(lambda f, eta, stage: None, None, 600.0)

    def fit(options):
        torch.manual_seed(0)  # the LoRA factors' initialisation: the same in both fits
        return _fit_cnn_gd(
            lambda: load_model(ckpt / "model.safetensors", meta), meta, images, Y, options, progress, 0.0, 1.0, 600.0
        )

    cfg_s, ten_s = fit(CalibrationOptions(gd_epochs=3, gd_max_shift=2))
    cfg_0, ten_0 = fit(CalibrationOptions(gd_epochs=3))
    assert (cfg_s["max_shift"], cfg_0["max_shift"]) == (2, 0)
    # The shifts reach the training: the same fit on unshifted frames learns another output layer.
    last = _last_linear(load_model(ckpt / "model.safetensors", meta), meta.arch)
    assert not torch.allclose(ten_s[f"{last}.weight"], ten_0[f"{last}.weight"])


def test_the_fine_tune_trains_every_convolution_unless_told_fewer(tmp_path):
    """A new fingertip's lens and lighting reach the first convolutions, so by default the fine-tune trains them
    all and the adapter carries every one; ``gd_convs`` keeps it to the last ones."""
    from tactile.calibration import CalibrationOptions, _conv_names, _fit_cnn_gd, _Progress

    ckpt = make_checkpoint(tmp_path / "p", size=32)
    meta = read_manifest(ckpt)
    parent = load_model(ckpt / "model.safetensors", meta).state_dict()
    names = _conv_names(load_model(ckpt / "model.safetensors", meta))
    assert len(names) > 1
    rng = np.random.default_rng(1)
    images = rng.integers(0, 2, (24, 32, 32), dtype=np.uint8) * 255
    Y = rng.uniform(-0.5, 0.5, (24, len(meta.targets.names)))
    progress = _Progress(lambda f, eta, stage: None, None, 600.0)

    def fit(**kw):
        return _fit_cnn_gd(  # on a channels_last copy, as calibrate() makes them
            lambda: load_model(ckpt / "model.safetensors", meta).to(memory_format=torch.channels_last),
            meta,
            images,
            Y,
            CalibrationOptions(gd_epochs=2, **kw),
            progress,
            0.0,
            1.0,
            600.0,
        )

    cfg, ten = fit()
    assert cfg["convs"] == names
    assert all(t.is_contiguous() for t in ten.values())  # stored as the store's safetensors want them
    for c in names:  # each one trained, not copied
        assert not torch.allclose(ten[f"{c}.weight"], parent[f"{c}.weight"]), c
    cfg1, ten1 = fit(gd_convs=1)
    assert cfg1["convs"] == names[-1:]
    assert not any(k.startswith(tuple(c + "." for c in names[:-1])) for k in ten1)
    for bad in ({"gd_convs": 0}, {"gd_max_shift": -1}, {"gd_l2sp": -0.1}, {"gd_l2sp": float("nan")}, {"loss": "huber"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            CalibrationOptions(**bad)
    # The loss reaches the fine-tune and its record: the same fit under L1 learns other weights.
    cfg_l1, ten_l1 = fit(loss="l1")
    assert (cfg_l1["loss"], cfg["loss"]) == ("l1", "mse")
    assert not torch.allclose(ten_l1[f"{names[-1]}.weight"], ten[f"{names[-1]}.weight"])


def test_the_l2sp_penalty_keeps_the_fine_tune_near_the_parent(tmp_path):
    """``gd_l2sp`` adds lam * ||theta - theta_parent||^2 to the loss: the larger lam, the nearer the parent the
    fine-tuned convolutions stay; 0 (the default) leaves the fit as it was."""
    from tactile.calibration import CalibrationOptions, _fit_cnn_gd, _Progress

    ckpt = make_checkpoint(tmp_path / "p", size=32)
    meta = read_manifest(ckpt)
    parent = load_model(ckpt / "model.safetensors", meta).state_dict()
    rng = np.random.default_rng(2)
    images = rng.integers(0, 2, (24, 32, 32), dtype=np.uint8) * 255
    Y = rng.uniform(-0.5, 0.5, (24, len(meta.targets.names)))

    def moved(lam: float) -> float:
        torch.manual_seed(0)
        cfg, ten = _fit_cnn_gd(
            lambda: load_model(ckpt / "model.safetensors", meta).to(memory_format=torch.channels_last),
            meta,
            images,
            Y,
            CalibrationOptions(gd_epochs=4, gd_l2sp=lam, lr=3e-3),
            _Progress(lambda f, eta, stage: None, None, 600.0),
            0.0,
            1.0,
            600.0,
        )
        return sum(float(((ten[f"{c}.weight"] - parent[f"{c}.weight"]) ** 2).sum()) for c in cfg["convs"])

    free, light, heavy = moved(0.0), moved(1.0), moved(100.0)
    assert free > light > heavy > 0, (free, light, heavy)


def test_adapter_chain_verify_parent_hash_and_rm_refused(tmp_path):
    from typer.testing import CliRunner

    from model_store.cli import app as store_cli

    store = _store_with_parent(tmp_path)
    names, fr, labels = _upload(24, store, "base")
    out = calibrate_sensor(store, "tip", _csv(names, labels), dict(zip(names, fr)))
    assert out["status"] == "succeeded", out
    ref = out["model"]
    name, _, version = ref.partition(":")
    info = store.resolve(ref)
    assert (
        info.parent == "base:1"
        and info.manifest["adapter"]["parent_sha256"] == store.resolve("base:1").files["model.safetensors"]
    )
    # Adapter tensors only: far smaller than the parent's weights.
    assert info.weights.stat().st_size < store.resolve("base:1").weights.stat().st_size / 4
    assert store.get_sensor("tip").model == ref and store.get_sensor("tip").previous_model == "base"
    assert all(r.ok for r in store.verify_all()), store.verify_all()
    with pytest.raises(ConflictError, match=r"parent of adapter version\(s\) " + ref):
        store.remove("base", "1", force=True)
    r = CliRunner().invoke(store_cli, ["rm", "base", "1", "--force", "--store", str(store.root)])
    assert r.exit_code == 1 and "parent of adapter" in r.output
    # An adapter recorded against other parent weights is caught by verify (and refused at load).
    manifest = {k: v for k, v in info.manifest.items() if k not in ("name", "version", "created", "files", "parent")}
    manifest["adapter"] = {**manifest["adapter"], "parent_sha256": "0" * 64}
    bad = store.publish(name, info.weights.read_bytes(), manifest, parent="base:1", aliases=())
    failing = [r for r in store.verify_all() if not r.ok]
    assert [r.subject for r in failing] == [bad.ref] and "fitted on other weights" in failing[0].error
    r = CliRunner().invoke(store_cli, ["verify", bad.ref, "--store", str(store.root)])
    assert r.exit_code == 1
    with pytest.raises(Exception, match="adapter was fitted on"):
        load_version(store, bad.name, bad.version)


def test_adapter_and_binding_are_one_store_change(tmp_path, monkeypatch):
    """Publishing the adapter and re-binding the sensor used to be two changes: a failure between them (a full disk)
    left a served adapter version the sensor did not use."""
    from model_store.errors import StoreFullError

    store = _store_with_parent(tmp_path)
    names, fr, labels = _upload(24, store, "base")
    real_get = store.get_sensor
    calls = []

    def get_sensor(sid):
        calls.append(sid)
        if len(calls) > 1:  # the re-binding's read, inside the publish
            raise StoreFullError("the model store's disk is full (injected); nothing was changed")
        return real_get(sid)

    monkeypatch.setattr(store, "get_sensor", get_sensor)
    with pytest.raises(StoreFullError):
        calibrate_sensor(store, "tip", _csv(names, labels), dict(zip(names, fr)))
    monkeypatch.setattr(store, "get_sensor", real_get)
    assert len(calls) == 2
    assert store.list_models() == ["base"]  # no adapter model, no version of it
    assert store.get_sensor("tip").model == "base"


def test_calibration_that_cannot_help_is_refused_and_keeps_the_binding(tmp_path):
    store = _store_with_parent(tmp_path)
    names, fr, labels = _upload(24, store, "base", kind="exact")
    out = calibrate_sensor(store, "tip", _csv(names, labels), dict(zip(names, fr)))
    assert out["status"] == "failed" and "does not help" in out["error"]
    m = out["metrics"]
    # "Not better" as the rule reads it: exact labels leave both scores at float32 rounding (~1e-7), either way.
    assert m["score_after"] >= m["score_before"] - MIN_IMPROVEMENT and set(m["before"]) == set(m["after"]) == {
        "z",
        "Rx",
        "Ry",
        "Fx",
        "Fy",
        "Fz",
    }
    assert store.get_sensor("tip").model == "base" and store.list_models() == ["base"]


def _parent_and_upload(tmp_path, n: int = 24, **config):
    """A store with the parent ``base``, its manifest and weights, and ``n`` uploaded frames prepared against it."""
    store = _store_with_parent(tmp_path, **config)
    names, fr, labels = _upload(n, store, "base")
    info = store.resolve("base")
    meta = read_manifest(info.manifest)
    weights = store.weights_bytes(info.name, info.version)
    return store, meta, weights, prepare_set(_csv(names, labels), dict(zip(names, fr)), meta)


def test_the_served_adapter_is_refitted_on_every_frame_once_the_held_back_ones_have_judged_it(tmp_path):
    """The held-back frames judge the recipe on a fit that never saw them; the adapter served is the same recipe
    fitted again on all the uploaded frames, and the before/after figures stay the judged fit's."""
    from tactile.calibration import CalibrationOptions, calibrate

    store, meta, weights, cal = _parent_and_upload(tmp_path)

    def run(refit: bool):
        opts = CalibrationOptions(refit_all=refit, gd_epochs=3, estimate_rotation=False)
        return calibrate(lambda: load_model(weights, meta), meta, load_model(weights, meta), cal, opts)

    judged, served = run(False), run(True)
    assert judged.improved and served.improved
    assert judged.served_frames == judged.fit_frames == 18 and judged.heldout_frames == 6
    assert served.served_frames == 24 and served.metrics()["served_frames"] == 24
    epochs = f" ({served.config['epochs']} epochs)" if "epochs" in served.config else ""  # a fine-tune's refit
    assert served.method == f"{judged.method}, refitted on all 24 frames{epochs}"
    assert (served.before, served.after) == (judged.before, judged.after)
    assert served.tensors.keys() == judged.tensors.keys()
    assert any(not torch.equal(served.tensors[k], judged.tensors[k]) for k in judged.tensors)
    # A refused calibration is not refitted: nothing of it is served.
    names, fr, labels = _upload(24, store, "base", kind="exact")
    cal = prepare_set(_csv(names, labels), dict(zip(names, fr)), meta)
    refused = run(True)
    assert not refused.improved and refused.served_frames == refused.fit_frames == 18


def test_the_closed_form_fit_replaces_the_fine_tune_only_by_its_margin_on_the_inner_split(tmp_path):
    """Labels that an affine map of the parent's outputs fits: the closed form wins the inner split. It is chosen
    while its lead there is larger than ``closed_form_min_gain``, and the fine-tune is chosen once the margin asks
    for more than that lead."""
    from tactile.calibration import calibrate

    store, meta, weights, cal = _parent_and_upload(tmp_path)

    def run(gain: float):
        opts = CalibrationOptions(gd_epochs=3, estimate_rotation=False, refit_all=False, closed_form_min_gain=gain)
        return calibrate(lambda: load_model(weights, meta), meta, load_model(weights, meta), cal, opts)

    free = run(0.0)
    inner = {k.split(" ")[1].split("(")[0]: v for k, v in free.candidates.items() if k.startswith("inner-val")}
    closed, tuned = min(v for k, v in inner.items() if k != "fine-tuned"), inner["fine-tuned"]
    assert closed < tuned and not free.method.startswith("fine-tuned"), free.candidates
    lead = 1.0 - closed / tuned
    assert not run(0.9 * lead).method.startswith("fine-tuned")
    assert run(min(0.99, 1.1 * lead)).method.startswith("fine-tuned")
    with pytest.raises(ValueError, match="closed_form_min_gain"):
        CalibrationOptions(closed_form_min_gain=1.0)


def test_a_blurmax_parent_is_calibrated_and_its_adapter_serves_on_the_same_architecture(tmp_path):
    """An anti-aliased parent (pool "blurmax") goes through the same fine-tune: its blur is fixed, not an adapted
    convolution, so the adapter holds only the parent's own tensors and loads back onto a blurmax network."""
    from tactile.calibration import CalibrationOptions, calibrate

    _, meta, weights, cal = _parent_and_upload(tmp_path, pool="blurmax")
    assert meta.config["pool"] == "blurmax"
    opts = CalibrationOptions(gd_epochs=3, refit_all=False, estimate_rotation=False)
    result = calibrate(lambda: load_model(weights, meta), meta, load_model(weights, meta), cal, opts)
    assert result.improved and result.tensors
    assert not any("blur" in k for k in result.tensors)
    parent = load_model(weights, meta)
    served = adapt_model(load_model(weights, meta), meta.arch, result.config, result.tensors)
    pools = [type(m).__name__ for m in served.conv if "Pool" in type(m).__name__]
    assert pools == ["BlurMaxPool2d"] * 4
    x = torch.rand(4, 1, 32, 32)
    with torch.inference_mode():
        assert not torch.allclose(served(x), parent(x))


def test_a_cnn_calibration_runs_its_parent_copies_channels_last(tmp_path):
    """oneDNN's NHWC convolutions make a CNN fine-tuning step about twice as fast on CPU: every copy of the parent
    the calibration builds (rotation search, closed-form fits, fine-tunes, the before/after merge) is made
    channels_last (the fine-tune's stored tensors are contiguous: see the every-convolution test)."""
    from tactile.calibration import CalibrationOptions, calibrate

    _, meta, weights, cal = _parent_and_upload(tmp_path)
    built = []

    def loader():
        built.append(load_model(weights, meta))
        return built[-1]

    calibrate(loader, meta, load_model(weights, meta), cal, CalibrationOptions(gd_epochs=3, refit_all=False))
    assert len(built) >= 5  # rotation search, closed-form fit, the trial fine-tune, the judge, the merge
    for model in built:
        convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d) and m.in_channels > 1]
        assert convs and all(c.weight.is_contiguous(memory_format=torch.channels_last) for c in convs)
        assert not any(c.weight.is_contiguous() for c in convs)


def test_a_fine_tune_is_refitted_only_when_the_time_left_affords_the_epochs_it_was_judged_with(tmp_path, monkeypatch):
    """The fine-tune's refit runs the judged fit's epochs on all the frames, or not at all: a refit cut short by the
    budget would not be the recipe the held-back frames judged."""
    import tactile.calibration as calibration

    store = _store_with_parent(tmp_path)
    info = store.resolve("base")
    meta = read_manifest(info.manifest)
    weights = store.weights_bytes(info.name, info.version)
    # Labels from the parent with its last convolution changed: what the fine-tune (which trains it) can learn.
    teacher = load_model(weights, meta)
    conv = teacher.get_submodule(calibration._conv_names(teacher)[-1])
    with torch.no_grad():
        conv.weight.mul_(-2.0)
    fr = tip_frames(24, seed=3)
    names = [f"image_{i}.png" for i in range(24)]
    norm = meta.targets.normalise(Predictor(teacher, meta).predict([decode_frame(f) for f in fr]))
    norm = (norm - norm.mean(0)) / (norm.std(0) + 1e-9) * 0.3
    cal = prepare_set(_csv(names, meta.targets.denormalise(np.clip(norm, -0.9, 0.9))), dict(zip(names, fr)), meta)
    closed = calibration._fit_cnn_closed

    def only_identity(*args, **kwargs):  # the closed-form side offers nothing, so the fine-tune wins its comparison
        _, _, _, scores = closed(*args, **kwargs)
        return {"format": 1, "kind": "cnn", "bn_stats": False, "head": False, "affine": False}, {}, "identity", scores

    monkeypatch.setattr(calibration, "_fit_cnn_closed", only_identity)
    opts = calibration.CalibrationOptions(gd_epochs=30, lr=3e-3, estimate_rotation=False)

    def run():
        return calibration.calibrate(lambda: load_model(weights, meta), meta, load_model(weights, meta), cal, opts)

    served = run()
    assert served.improved and served.method.startswith("fine-tuned"), served.method
    assert served.method.endswith("refitted on all 24 frames (30 epochs)") and served.served_frames == 24
    assert served.config["epochs"] == 30
    # A plan that shortens both (what plan_fine_tunes gives a slower machine): the judged fit runs it, and the
    # refit, which the plan lets start, runs its own 30 epochs when the time left affords them (here it does).
    plan = calibration.plan_fine_tunes
    monkeypatch.setattr(calibration, "plan_fine_tunes", lambda *a: (12, 12))
    shortened = run()
    assert shortened.method.endswith("(12 epochs), refitted on all 24 frames (30 epochs)"), shortened.method
    assert shortened.config["epochs"] == 30 and shortened.served_frames == 24
    monkeypatch.setattr(calibration, "plan_fine_tunes", plan)
    # A frame-pass cap under gd_epochs (18 judged frames x 10 epochs, the refit 7 on 24) with the time to spare:
    # the planner lengthens both to gd_epochs, and the refit runs the lengthened plan, not its cap's 7.
    capped = dataclasses.replace(opts, gd_frame_passes=180)
    res = calibration.calibrate(lambda: load_model(weights, meta), meta, load_model(weights, meta), cal, capped)
    assert res.method.endswith("(30 epochs), refitted on all 24 frames (30 epochs)"), res.method
    unlengthened = dataclasses.replace(capped, gd_budget_fill=0.0)
    res = calibration.calibrate(lambda: load_model(weights, meta), meta, load_model(weights, meta), cal, unlengthened)
    assert res.method.endswith("(10 epochs), refitted on all 24 frames (7 epochs)"), res.method
    # The same calibration with no time left after the held-back check: the judged fit is served as it is.
    left = calibration._Sub.left
    monkeypatch.setattr(calibration._Sub, "left", lambda self: 0.0 if self.a == 0.55 else left(self))
    kept = run()
    assert kept.method.endswith("not refitted (the time left could not afford it)") and kept.served_frames == 18
    assert (kept.before, kept.after) == (served.before, served.after)
    # Too little time for both from the start: no refit is planned, and the judged fit is not shortened for one.
    margin = calibration._check_reserve_s(opts)
    monkeypatch.setattr(calibration._Sub, "left", lambda self: margin + 0.01 if self.a == 0.05 else left(self))
    tight = run()
    assert tight.method.endswith("not refitted (the time left could not afford it)") and tight.served_frames == 18


def test_a_short_budget_shortens_the_judged_fit_and_its_refit_alike_or_drops_the_refit():
    """At the planned epochs when both fit; both shortened to the same epochs (a tenth of the time spare) when that
    keeps refit_min_epochs_fraction of the plan; else the judged fit keeps its plan and no refit is planned."""
    from tactile.calibration import CalibrationOptions, plan_fine_tunes

    opts = CalibrationOptions()  # 200 epochs, 16,000 frame passes: 75 frames plan 200 epochs, 100 frames 160
    assert plan_fine_tunes(5e-3, 155.0, 75, 100, opts) == (200, 160)  # 5 ms x (15,000 + 16,000) passes = 155 s
    # 150 s: 0.9 x 150 / (5 ms x 175) = 154 epochs each, above 0.4 x 200.
    assert plan_fine_tunes(5e-3, 150.0, 75, 100, opts) == (154, 154)
    assert plan_fine_tunes(5e-3, 60.0, 75, 100, opts) == (200, None)  # 61 epochs: below 0.4 x 200
    assert plan_fine_tunes(5e-3, 60.0, 75, 100, CalibrationOptions(refit_min_epochs_fraction=0.3)) == (61, 61)
    assert plan_fine_tunes(5e-3, 150.0, 75, 100, CalibrationOptions(refit_min_epochs_fraction=1.0)) == (200, None)
    assert plan_fine_tunes(5e-3, 1.0, 75, 0, opts) == (200, None)  # no refit asked for
    # 300 frames judged, 400 refitted: the frame-pass cap plans 53 and 40 epochs (31.9 s at 1 ms a pass).
    assert plan_fine_tunes(1e-3, 32.0, 300, 400, opts) == (53, 40)
    assert plan_fine_tunes(1e-3, 25.0, 300, 400, opts) == (32, 32)  # 0.9 x 25 / 0.7 s an epoch of both
    assert plan_fine_tunes(1e-3, 15.0, 300, 400, opts) == (53, None)  # 19 epochs: below 0.4 x 53
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="refit_min_epochs_fraction"):
            CalibrationOptions(refit_min_epochs_fraction=bad)


def test_spare_time_lengthens_the_judged_fit_and_its_refit_alike_up_to_gd_epochs():
    """The frame-pass cap is what a slow machine must afford; where the cap's plan leaves time unused, both fits
    are lengthened by one factor into gd_budget_fill of the time left, each to at most gd_epochs."""
    from tactile.calibration import CalibrationOptions, plan_fine_tunes

    opts = CalibrationOptions()  # gd_budget_fill 0.8
    # 31.9 s of planned passes at 1 ms; 100 s left: 0.8 x 100 / 31.9 = 2.51x, so 53 -> 132 and 40 -> 100 epochs.
    assert plan_fine_tunes(1e-3, 100.0, 300, 400, opts) == (132, 100)
    assert plan_fine_tunes(1e-3, 1e6, 300, 400, opts) == (200, 200)  # never past gd_epochs
    # 100 frames: 75 judged at 200 (gd_epochs already), the refit's 160 lengthened to 200.
    assert plan_fine_tunes(2e-3, 250.0, 75, 100, opts) == (200, 200)
    # Within a fifth of the plan's cost nothing is lengthened: 0.8 x 35 / 31.9 s < 1.
    assert plan_fine_tunes(1e-3, 35.0, 300, 400, opts) == (53, 40)
    # No refit asked for: the judged fit alone is lengthened (400 frames: 40 epochs, 16 s at 1 ms a pass).
    assert plan_fine_tunes(1e-3, 60.0, 400, 0, opts) == (120, None)
    # Off: the cap is the plan, as before.
    assert plan_fine_tunes(1e-3, 1e6, 300, 400, CalibrationOptions(gd_budget_fill=0.0)) == (53, 40)
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="gd_budget_fill"):
            CalibrationOptions(gd_budget_fill=bad)


# ------------------------------------------------------------------------------------------------ service


@pytest.fixture
def client(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir, calibration_min_frames=10, calibration_niceness=0)) as c:
        yield c


def _wait_job(c, job_id, states=("succeeded", "failed", "cancelled"), timeout=90.0):
    return wait_for(
        lambda: (j := c.get(f"/v1/calibrations/{job_id}").json())["status"] in states and j,
        timeout=timeout,
        interval=0.2,
        what=f"calibration {job_id} in {states}",
    )


def test_calibration_job_lifecycle_rebinds_the_sensor_and_serves_the_adapter(client, tmp_path):
    store = ModelStore(tmp_path / "store")
    names, fr, labels = _upload(30, store)
    r = client.post("/v1/sensors/sim_tip_0/calibrations", headers=AUTH, files=_files(_csv(names, labels), names, fr))
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] == "queued" and job["sensor"] == "sim_tip_0" and job["frames"] == 30
    assert r.headers["location"] == f"/v1/calibrations/{job['id']}"
    seen = {job["status"]}
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        j = client.get(f"/v1/calibrations/{job['id']}").json()
        seen.add(j["status"])
        assert 0.0 <= j["progress"] <= 1.0
        if j["status"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.05)
    assert j["status"] == "succeeded", j
    assert {"queued", "running", "succeeded"} <= seen
    assert j["model"] == "cal-sim_tip_0:1" and j["progress"] == 1.0
    assert j["metrics"]["score_after"] < j["metrics"]["score_before"]
    assert set(j["metrics"]["before"]) == {"z", "Rx", "Ry", "Fx", "Fy", "Fz"}
    assert [x["id"] for x in client.get("/v1/sensors/sim_tip_0/calibrations").json()] == [job["id"]]
    # The sensor is re-bound and served from the adapter version; the others keep the parent.
    wait_for(
        lambda: (
            client.get("/v1/sensors/sim_tip_0").json().get("version") == "1"
            and client.get("/v1/sensors/sim_tip_0").json()["model"] == "cal-sim_tip_0:1"
        ),
        what="re-bound",
    )
    body = client.post(
        "/v1/predict", json={"sensor": "sim_tip_0", "frames": [__import__("base64").b64encode(fr[0]).decode()]}
    ).json()
    assert body["model"] == "cal-sim_tip_0" and body["version"] == "1"
    model, meta, _ = load_version(store, "cal-sim_tip_0", "1")
    expected = Predictor(model, meta).predict([decode_frame(fr[0])])[0]
    got = np.array([body["predictions"][0][t] for t in meta.targets.names])
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)
    other = client.post(
        "/v1/predict", json={"sensor": "sim_tip_1", "frames": [__import__("base64").b64encode(fr[0]).decode()]}
    ).json()
    assert other["model"] == "default"
    # Rollback is one call, and a second one undoes it.
    r = client.post("/v1/sensors/sim_tip_0/rollback", headers=AUTH)
    assert r.status_code == 200 and r.json() == {
        "id": "sim_tip_0",
        "model": "default",
        "previous_model": "cal-sim_tip_0:1",
    }
    wait_for(lambda: client.get("/v1/sensors/sim_tip_0").json()["model"] == "default", what="rolled back")
    assert client.post("/v1/sensors/sim_tip_2/rollback", headers=AUTH).status_code == 409


def test_a_calibration_that_does_not_help_ends_failed_through_the_app(client, tmp_path):
    # Labels equal to the parent's own outputs: nothing can beat it on the held-back frames (a shuffle would not
    # do: a constant beats a model whose outputs no longer match the labels, so calibrating would rightly help).
    store = ModelStore(tmp_path / "store")
    names, fr, labels = _upload(24, store, kind="exact")
    r = client.post("/v1/sensors/sim_tip_1/calibrations", headers=AUTH, files=_files(_csv(names, labels), names, fr))
    assert r.status_code == 202, r.text
    j = _wait_job(client, r.json()["id"])
    assert j["status"] == "failed" and "does not help" in j["error"] and j["model"] is None
    assert (
        j["metrics"]["score_after"] >= j["metrics"]["score_before"] - MIN_IMPROVEMENT
        and j["metrics"]["before"]
        and j["metrics"]["after"]
    )
    assert client.get("/v1/sensors/sim_tip_1").json()["model"] == "default"
    assert store.get_sensor("sim_tip_1").previous_model is None and store.list_models() == ["default"]


def test_bad_uploads_get_4xx_naming_the_problem_and_write_nothing(client, tmp_path):
    store = ModelStore(tmp_path / "store")
    names, fr, labels = _upload(12, store)
    ok_csv = _csv(names, labels)

    def post(files, sensor="sim_tip_0", headers=AUTH):
        return client.post(f"/v1/sensors/{sensor}/calibrations", headers=headers, files=files)

    bad = labels.copy()
    bad[4, 1] = 300.0
    r = post(_files(_csv(names, bad), names, fr))
    assert r.status_code == 422 and "row 5 (image_4.png): pose_Rx = 300 deg is outside" in r.json()["error"]
    r = post(_files(ok_csv, names[:-1], fr[:-1]))
    assert r.status_code == 422 and "row 12 names frame 'image_11.png', which was not uploaded" in r.json()["error"]
    r = post(_files(ok_csv, names + ["extra.png"], fr + [fr[0]]))
    assert r.status_code == 422 and "'extra.png' was uploaded but no row" in r.json()["error"]
    r = post(_files(_csv(names[:5], labels[:5]), names[:5], fr[:5]))
    assert r.status_code == 422 and "5 labelled frames; a calibration needs at least 10" in r.json()["error"]
    r = post(_files(ok_csv, names, fr), sensor="no_such_tip")
    assert r.status_code == 404 and "no_such_tip" in r.json()["error"]
    assert post(_files(ok_csv, names, fr), headers={}).status_code == 401
    r = client.post(
        "/v1/sensors/sim_tip_0/calibrations", headers=AUTH, files=[("frames", ("a.png", fr[0], "image/png"))]
    )
    assert r.status_code == 422 and "targets" in r.json()["error"]
    assert client.get("/v1/calibrations/cal-20990101T000000-00000000").status_code == 404
    assert client.get("/v1/sensors/sim_tip_0/calibrations").json() == []
    assert CalibrationJobs(store.root).list() == [] and store.list_models() == ["default"]


def test_cancel_queued_and_running_jobs_and_one_job_per_sensor(tmp_path, default_dir, monkeypatch):
    monkeypatch.setenv(ENV_TEST_HOLD, "60")  # the worker holds its job in "running" until cancelled
    settings = make_settings(
        tmp_path, default_dir, calibration_min_frames=10, calibration_niceness=0, calibration_queue_size=1
    )
    with running(settings) as c:
        store = ModelStore(tmp_path / "store")
        names, fr, labels = _upload(12, store)
        files = _files(_csv(names, labels), names, fr)
        first = c.post("/v1/sensors/sim_tip_0/calibrations", headers=AUTH, files=files).json()
        r = c.post("/v1/sensors/sim_tip_0/calibrations", headers=AUTH, files=files)
        assert r.status_code == 409 and first["id"] in r.json()["error"]
        _wait_job(c, first["id"], states=("running",), timeout=60)
        second = c.post("/v1/sensors/sim_tip_1/calibrations", headers=AUTH, files=files).json()
        assert c.get(f"/v1/calibrations/{second['id']}").json()["status"] == "queued"
        r = c.post("/v1/sensors/sim_tip_2/calibrations", headers=AUTH, files=files)  # one running, one waiting: full
        assert r.status_code == 503 and r.json()["code"] == "queue_full" and int(r.headers["Retry-After"]) >= 30
        assert c.delete(f"/v1/calibrations/{second['id']}").status_code == 401
        r = c.delete(f"/v1/calibrations/{second['id']}", headers=AUTH)
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        r = c.delete(f"/v1/calibrations/{first['id']}", headers=AUTH)
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert c.delete(f"/v1/calibrations/{first['id']}", headers=AUTH).status_code == 409
        time.sleep(0.5)  # the queue must not start the cancelled job
        for j in (first, second):
            assert c.get(f"/v1/calibrations/{j['id']}").json()["status"] == "cancelled"
        assert [s["model"] for s in c.get("/v1/sensors").json()] == ["default"] * 3
        assert store.list_models() == ["default"]


def test_a_job_left_running_by_a_crash_is_failed_on_restart(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir)
    ModelStore(settings.store)
    jobs = CalibrationJobs(settings.store)
    rec = jobs.create("sim_tip_0", b"sensor_image,pose_z\n", {})
    jobs.update(rec["id"], status="running")
    with running(settings) as c:
        j = c.get(f"/v1/calibrations/{rec['id']}").json()
        assert j["status"] == "failed" and "stopped while this calibration was running" in j["error"]


# ------------------------------------------------------------------------------------------------ CLI


def test_tactile_calibrate_cli_against_a_store(tmp_path):
    from typer.testing import CliRunner

    from tactile.calibrate_cli import app as cli

    store = _store_with_parent(tmp_path)
    names, fr, labels = _upload(40, store, "base")
    data = tmp_path / "tip_data"
    (data / "processed_images").mkdir(parents=True)
    (data / "targets_images.csv").write_bytes(_csv(names, labels))
    for n, f in zip(names, fr):
        (data / "processed_images" / n).write_bytes(f)
    r = CliRunner().invoke(
        cli,
        ["--sensor", "tip", "--data", str(data), "--frames", "30", "--seed", "1", "--store", str(store.root), "--json"],
    )
    assert r.exit_code == 0, r.output
    rec = json.loads(r.stdout[r.stdout.index("{") :])
    assert rec["status"] == "succeeded" and rec["model"] == "cal-tip:1"
    assert rec["metrics"]["fit_frames"] + rec["metrics"]["heldout_frames"] == 30
    assert store.get_sensor("tip").model == "cal-tip:1"
    r = CliRunner().invoke(cli, ["--sensor", "tip", "--data", str(data), "--store", str(store.root), "--server", "x"])
    assert r.exit_code == 2 and "exactly one" in r.output


def test_tacvit_parent_gets_a_lora_adapter_that_serves_merged(tmp_path):
    from tactile.calibration import CalibrationOptions
    from tactile.checkpoint import validate_checkpoint

    store = ModelStore(tmp_path / "store")
    ckpt = make_checkpoint(tmp_path / "vit", arch="tacvit_test", size=32)
    store.publish(
        "vit",
        ckpt / "model.safetensors",
        json.loads((ckpt / "manifest.json").read_text()),
        validate=validate_checkpoint,
    )
    store.put_sensor(SensorRecord(id="tip", model="vit"))
    names, fr, labels = _upload(24, store, "vit")
    out = calibrate_sensor(
        store, "tip", _csv(names, labels), dict(zip(names, fr)), CalibrationOptions(lora_epochs=15, lr=3e-3)
    )
    assert out["status"] == "succeeded", out
    info = store.resolve(out["model"])
    ad = info.manifest["adapter"]
    assert ad["kind"] == "lora" and ad["config"]["lora"]["r"] == 4
    model, _, _ = load_version(store, info.name, info.version)
    assert not any("lora" in n for n, _ in model.named_parameters())  # served merged, as a plain TacViT
    assert all(r.ok for r in store.verify_all())


def test_tactile_calibrate_cli_against_a_server(tmp_path, default_dir):
    from typer.testing import CliRunner

    from support import KEY, LiveServer
    from tactile.calibrate_cli import app as cli

    with LiveServer(make_settings(tmp_path, default_dir, calibration_niceness=0)) as server:
        store = ModelStore(tmp_path / "store")
        names, fr, labels = _upload(30, store)
        data = tmp_path / "tip_data"
        (data / "processed_images").mkdir(parents=True)
        (data / "targets_images.csv").write_bytes(_csv(names, labels))
        for n, f in zip(names, fr):
            (data / "processed_images" / n).write_bytes(f)
        r = CliRunner().invoke(
            cli,
            [
                "--sensor",
                "sim_tip_2",
                "--data",
                str(data),
                "--frames",
                "25",
                "--server",
                server.http,
                "--api-key",
                KEY,
                "--json",
            ],
        )
        assert r.exit_code == 0, r.output
        rec = json.loads(r.stdout[r.stdout.index("{") :])
        assert rec["status"] == "succeeded" and rec["frames"] == 25 and rec["model"] == "cal-sim_tip_2:1"
        assert store.get_sensor("sim_tip_2").model == "cal-sim_tip_2:1"
        r = CliRunner().invoke(cli, ["--sensor", "sim_tip_2", "--data", str(data), "--server", server.http])
        assert r.exit_code == 2 and "401" in r.output  # no key


def test_a_worker_killed_mid_job_fails_the_job_and_the_next_one_runs(tmp_path, default_dir, monkeypatch):
    import os
    import signal

    monkeypatch.setenv(ENV_TEST_HOLD, "60")
    settings = make_settings(tmp_path, default_dir, calibration_min_frames=10, calibration_niceness=0)
    with running(settings) as c:
        store = ModelStore(tmp_path / "store")
        names, fr, labels = _upload(12, store)
        files = _files(_csv(names, labels), names, fr)
        first = c.post("/v1/sensors/sim_tip_0/calibrations", headers=AUTH, files=files).json()
        job = _wait_job(c, first["id"], states=("running",), timeout=60)
        second = c.post("/v1/sensors/sim_tip_1/calibrations", headers=AUTH, files=files).json()
        os.kill(CalibrationJobs(store.root).get(job["id"])["pid"], signal.SIGKILL)  # an OOM kill, say
        done = _wait_job(c, first["id"])
        assert done["status"] == "failed" and "worker exited with code -9" in done["error"]
        assert _wait_job(c, second["id"], states=("running",), timeout=60)["status"] == "running"
        c.delete(f"/v1/calibrations/{second['id']}", headers=AUTH)
        assert store.get_sensor("sim_tip_0").model == "default" and store.list_models() == ["default"]


def test_a_turned_skin_is_found_and_the_sensor_is_bound_at_that_angle_and_rolled_back_with_it(tmp_path):
    """Frames of a fingertip mounted a quarter turn off the parent's sensor, labelled with what the parent says about
    the same contacts unturned: the calibration finds the angle (270 deg undoes a 90 deg counter-clockwise turn),
    fits there, binds the sensor at it (the earlier preprocessing kept), and a rollback restores both."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from tactile.frames import encode_png

    store = _store_with_parent(tmp_path)
    store.put_sensor(SensorRecord(id="tip", model="base", preprocess_overrides={"input_mode": "raw"}))
    fr = tip_frames(40, seed=5)
    labels = np.clip(_parent_outputs(store, "base", fr), -10, 10)
    meta = read_manifest(store.resolve("base").manifest)
    lo, hi = meta.targets.bounds()
    labels = np.clip(labels, lo, hi)
    turned = [encode_png(np.ascontiguousarray(np.rot90(decode_frame(f)))) for f in fr]
    names = [f"image_{i}.png" for i in range(len(fr))]
    out = calibrate_sensor(store, "tip", _csv(names, labels), dict(zip(names, turned)))
    assert out["status"] == "succeeded", out
    rot = out["metrics"]["rotation"]
    assert rot["chosen_deg"] == 270.0 and rot["best_score"] < 1e-4 < rot["current_score"], rot
    assert out["metrics"]["rotate_deg"] == 270.0 and out["metrics"]["method"].startswith("rotate 270 deg")
    # The parent thresholds at its input size: the frames are binary there, so no gamma is estimated.
    assert "binary" in out["metrics"]["gamma_estimate"]["skipped"] and out["metrics"]["gamma"] == 1.0
    rec = store.get_sensor("tip")
    assert rec.preprocess_overrides == {"input_mode": "raw", "rotate_deg": 270.0}
    assert rec.previous_preprocess_overrides == {"input_mode": "raw"} and rec.previous_model == "base"
    # The service preprocesses the sensor's frames at that angle: its answer is the adapter's on the frame turned back.
    settings = make_settings(tmp_path, tmp_path / "parent", store=store.root)
    with TestClient(create_app(settings)) as client:
        wait_for(lambda: client.get("/v2/health/ready").status_code == 200, 60, what="ready")
        body = client.post(
            "/v1/predict", json={"sensor": "tip", "frames": [__import__("base64").b64encode(turned[0]).decode()]}
        ).json()
        model, ameta, _ = load_version(store, *out["model"].split(":"))
        expected = Predictor(model, ameta).predict([decode_frame(turned[0])], rec.preprocess_overrides)[0]
        unturned = Predictor(model, ameta).predict([decode_frame(turned[0])], {"input_mode": "raw"})[0]
        got = np.array([body["predictions"][0][t] for t in ameta.targets.names])
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)
        assert not np.allclose(got, unturned, rtol=1e-3, atol=1e-3)
        r = client.post("/v1/sensors/tip/rollback", headers=AUTH)
        assert r.status_code == 200, r.text
    rec = store.get_sensor("tip")
    assert rec.model == "base" and rec.preprocess_overrides == {"input_mode": "raw"}
    assert rec.previous_preprocess_overrides == {"input_mode": "raw", "rotate_deg": 270.0}


def test_pins_that_look_smaller_are_matched_by_a_gamma_and_the_sensor_is_bound_at_it(tmp_path):
    """Frames labelled with what the parent says about them at gamma 0.6 (their pins brightened): the calibration
    finds that gamma from the parent's error over its grid, fits there and binds the sensor at it, the earlier
    preprocessing kept for a rollback; the served adapter's answers at that gamma are the labels'. (No threshold:
    a frame thresholded at the model's size is binary, and a gamma does not change it.)"""
    store = _store_with_parent(tmp_path)
    own = {"input_mode": "raw", "thresh": None}
    store.put_sensor(SensorRecord(id="tip", model="base", preprocess_overrides=own))
    fr = tip_frames(40, seed=6)
    info = store.resolve("base")
    parent = Predictor.from_files(store.weights_bytes(info.name, info.version), info.manifest)
    decoded = [decode_frame(f) for f in fr]
    lo, hi = parent.meta.targets.bounds()
    labels = np.clip(parent.predict(decoded, {**own, "gamma": 0.6}), lo, hi)
    assert not np.allclose(labels, np.clip(parent.predict(decoded, own), lo, hi), atol=1e-3)
    names = [f"image_{i}.png" for i in range(len(fr))]
    out = calibrate_sensor(
        store, "tip", _csv(names, labels), dict(zip(names, fr)), CalibrationOptions(estimate_rotation=False)
    )
    assert out["status"] == "succeeded", out
    est = out["metrics"]["gamma_estimate"]
    # (An untrained parent moves little with the gamma, but its own answers at 0.6 are matched exactly.)
    assert est["chosen_gamma"] == 0.6 and est["scores"]["0.6"] < 0.1 * est["scores"]["1"], est
    assert out["metrics"]["gamma"] == 0.6 and out["metrics"]["method"].startswith("gamma 0.6 + ")
    rec = store.get_sensor("tip")
    assert rec.preprocess_overrides == {**own, "gamma": 0.6}
    assert rec.previous_preprocess_overrides == own and rec.previous_model == "base"
    model, ameta, _ = load_version(store, *out["model"].split(":"))
    got = Predictor(model, ameta).predict(decoded, rec.preprocess_overrides)
    np.testing.assert_allclose(got, labels, atol=0.05 * float(np.max(hi - lo)))


def _tactip_on_real(real_data):
    """The shipped tactip model, its manifest and 40 labelled frames (seed 0) of each real sensor as uploads."""
    from pathlib import Path

    from tactile.calibration import read_bristol_dir

    parent = Path(__file__).resolve().parents[2] / "service" / "tactip_model"
    meta = read_manifest(parent)
    model = load_model((parent / "model.safetensors").read_bytes(), meta)
    cals = {
        s: prepare_set(*read_bristol_dir(real_data / s, n=40, seed=0), meta) for s in ("cr_tactip", "franka_tactip_1")
    }
    return model, meta, cals


def test_the_rotation_estimate_on_real_sensors_finds_franka_turned_and_leaves_cr_tactip_alone(real_data):
    """The shipped tactip model was trained on cr_tactip: 40 labelled frames of cr_tactip keep its angle (0), 40 of
    franka_tactip_1 find it turned (the full 3000-frame scan's best is 120-125 deg), where the parent's tilt error is
    well under half its tilt error at 0 deg, and its depth error, which no turn of the skin can mend, is not made
    worse.

    Until 2026-12-24 this bounded the parent's overall score (depth and tilt together) at the turn by 0.6x its score
    unturned: 0.46x for the build until 2026-12-22, 0.58x for the 120-epoch MSE build. The L1 + blurmax build gives
    0.64x there, with its tilt at the turn as low as that build's (Rx 5.54 against 5.55 deg, Ry 6.72 against 6.03)
    and only its zero-shot depth larger (1.06 against 0.85 mm at either angle). The score's ratio measured how much
    of a parent's zero-shot error was depth; the turn is about tilt, so the bound is now on tilt, per target, and
    tighter: 0.43 / 0.41x for the MSE build, 0.44 / 0.47x for the L1 + blurmax build, 0.41 / 0.41x (depth 0.98x)
    for the 500-fingertip build, 0.43 / 0.40x (depth 1.02x) for the 5000-fingertip build of the evening of
    2026-12-24 and 0.40 / 0.39x (depth 1.09x, the closest any build has come to the depth bound) for its rebuild
    with ten pretraining epochs, shipped since 2026-12-25; 0.39 / 0.38x (depth 1.085x) since turned processed frames
    keep their pins' area (2026-12-25)."""
    from tactile.calibration import estimate_rotation

    model, meta, cals = _tactip_on_real(real_data)
    found = {
        s: estimate_rotation(model, meta.targets, cal, np.arange(40), CalibrationOptions()) for s, cal in cals.items()
    }
    assert found["cr_tactip"][0] == 0.0, found["cr_tactip"]
    deg, info = found["franka_tactip_1"]
    assert 110.0 <= deg <= 135.0 and info["best_deg"] == deg, info
    unturned, turned = info["current_mae"], info["best_mae"]
    assert turned["Rx"] < 0.5 * unturned["Rx"] and turned["Ry"] < 0.5 * unturned["Ry"], info
    assert turned["z"] < 1.1 * unturned["z"], info


def test_the_gamma_estimate_on_real_sensors_leaves_cr_tactip_alone_and_brightens_franka(real_data):
    """The shipped tactip model on 40 labelled frames of each real sensor, each at the angle the rotation estimate
    finds for it: cr_tactip, its own sensor, is best at gamma 1 (every other gamma of the grid at least 1.5x its
    error); franka_tactip_1, a TacTip of another type, is best below 1, where its tilt error falls by more than a
    tenth and its depth error is not made worse by more than one. Measured 2026-12-25: 0.7, tilt 0.80 / 0.71x, depth
    1.02x, the score 0.89x (just past the 0.9x at which the calibration takes it)."""
    from tactile.calibration import estimate_gamma, estimate_rotation

    model, meta, cals = _tactip_on_real(real_data)
    found = {}
    for sensor, cal in cals.items():
        deg, _ = estimate_rotation(model, meta.targets, cal, np.arange(40), CalibrationOptions())
        found[sensor] = estimate_gamma(model, meta.targets, cal, np.arange(40), deg, CalibrationOptions())
    gamma, info = found["cr_tactip"]
    assert gamma == 1.0 and info["best_gamma"] == 1.0, info
    assert all(v > 1.5 * info["scores"]["1"] for g, v in info["scores"].items() if g != "1"), info
    _, info = found["franka_tactip_1"]
    assert 0.4 < info["best_gamma"] < 1.0, info
    at_one, best = info["current_mae"], info["best_mae"]
    assert best["Rx"] < 0.9 * at_one["Rx"] and best["Ry"] < 0.9 * at_one["Ry"], info
    assert best["z"] < 1.1 * at_one["z"], info


def test_turning_the_targets_in_plane_turns_tilt_and_shear_and_keeps_depth_and_normal_force():
    from tactile.targets import turn_in_plane, turnable

    names = ("z", "Rx", "Ry", "Fx", "Fy", "Fz")
    v = np.array([[2.0, 10.0, 0.0, 0.5, 0.0, 3.0], [1.0, 3.0, 4.0, np.nan, 1.0, 2.0]], np.float32)
    out = turn_in_plane(v, names, 90.0)
    np.testing.assert_allclose(out[0], [2.0, 0.0, 10.0, 0.0, 0.5, 3.0], atol=1e-5)  # x towards y
    np.testing.assert_allclose(out[1, :3], [1.0, -4.0, 3.0], atol=1e-5)
    assert np.isnan(out[1, 3:5]).all() and out[1, 5] == 2.0  # half a pair labelled: the pair is unknown turned
    np.testing.assert_allclose(turn_in_plane(out, names, -90.0)[0], v[0], atol=1e-5)
    assert out.dtype == np.float32
    assert turnable(("z", "Rx", "Ry")) and not turnable(("z", "Rx"))
    with pytest.raises(ValueError, match="half of an in-plane pair"):
        turn_in_plane(v[:, :2], ("z", "Rx"), 10.0)


class _Centroid(torch.nn.Module):
    """A 'parent' that reads (Rx, Ry) off where a frame's brightness sits: x right, y down the image, or y up when
    ``mirrored`` (a camera that sees the skin the other way round)."""

    def __init__(self, size: int, reach: float, mirrored: bool):
        super().__init__()
        c = (size - 1) / 2.0
        ys, xs = torch.meshgrid(torch.arange(size) - c, torch.arange(size) - c, indexing="ij")
        self.register_buffer("xs", xs.flatten() / reach)
        self.register_buffer("ys", ys.flatten() / reach * (-1.0 if mirrored else 1.0))

    def forward(self, x):
        w = x.flatten(1)
        w = w / w.sum(1, keepdim=True)
        rx, ry = (w * self.xs).sum(1), (w * self.ys).sum(1)
        return torch.stack([torch.zeros_like(rx), rx, ry], 1)


def _blob_set(mirrored: bool, n: int = 30, size: int = 64, reach: float = 20.0):
    """Frames with a bright spot placed by their (Rx, Ry) labels, as ``_Centroid(mirrored)`` reads them."""
    from tactile.calibration import CalibrationSet
    from tactile.preprocess import PreprocessParams, preprocess
    from tactile.targets import TargetSpec

    spec = TargetSpec(names=("z", "Rx", "Ry"), ranges={"z": (0.0, 5.0), "Rx": (-25.0, 25.0), "Ry": (-25.0, 25.0)})
    rng = np.random.default_rng(0)
    values = np.column_stack([rng.uniform(1, 4, n), rng.uniform(-18, 18, (n, 2))]).astype(np.float32)
    c = (size - 1) / 2.0
    yy, xx = np.mgrid[:size, :size]
    decoded = []
    for _, rx, ry in values:
        px, py = c + rx / 25.0 * reach, c + (-ry if mirrored else ry) / 25.0 * reach
        decoded.append((255 * np.exp(-((xx - px) ** 2 + (yy - py) ** 2) / 18.0)).astype(np.uint8))
    params = PreprocessParams(size=size, input_mode="raw")
    images = np.stack([preprocess(f, params) for f in decoded])
    cal = CalibrationSet([f"{i}.png" for i in range(n)], values, spec.names, images, decoded, params)
    return spec, cal, _Centroid(size, reach, mirrored).eval()


@pytest.mark.parametrize("mirrored, expected", [(False, -1), (True, 1)])
def test_the_way_the_targets_turn_with_the_image_is_measured_from_the_parent(mirrored, expected):
    """Turning the image counter-clockwise on screen (y down) turns its (Rx, Ry) the other way for a camera that
    sees the skin as the image does, and the same way for a mirrored one; ``label_turn_sign`` tells them apart."""
    from tactile.calibration import CalibrationOptions, label_turn_sign, rotated_views

    spec, cal, parent = _blob_set(mirrored)
    idx = np.arange(len(cal.names))
    sign, info = label_turn_sign(parent, spec, cal, idx, 0.0, 15.0)
    assert sign == expected, info
    assert min(info["error_if_+1"], info["error_if_-1"]) < 0.2 * max(info["error_if_+1"], info["error_if_-1"]), info
    views, why_not = rotated_views(parent, spec, cal, idx, 0.0, CalibrationOptions(gd_rotate_deg=10.0))
    assert why_not is None and views.deltas == (-10.0, -5.0, 0.0, 5.0, 10.0) and views.sign == expected
    assert views.images.shape == (5, *cal.images.shape) and np.array_equal(views.images[2], cal.images)
    from tactile.targets import turn_in_plane

    for k, d in enumerate(views.deltas):  # each view's labels are what the parent reads off its turned frames
        np.testing.assert_allclose(views.Y[k], spec.normalise(turn_in_plane(cal.values, spec.names, expected * d)))
        read = parent(torch.from_numpy(views.images[k]).float().unsqueeze(1)).numpy()
        assert np.abs(read[:, 1:] - views.Y[k][:, 1:]).mean() < 0.02
    sub = views.take(idx[:7])
    assert sub.images.shape[:2] == (5, 7) and sub.sign == views.sign


def test_the_fine_tune_trains_on_turned_views_when_asked(tmp_path, monkeypatch):
    """With views, each epoch shows every frame at one of them: views that are the frames themselves fit what no
    views fit, turned ones another adapter, which records its views; ``calibrate`` hands the fit the views of its
    fitting frames when ``gd_rotate_deg`` asks; a bad angle or view count is refused."""
    import tactile.calibration as calmod
    from tactile.calibration import CalibrationOptions, RotatedViews, _fit_cnn_gd, _last_linear, _Progress

    ckpt = make_checkpoint(tmp_path / "p", size=32)
    meta = read_manifest(ckpt)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 2, (24, 32, 32), dtype=np.uint8) * 255
    Y = rng.uniform(-0.5, 0.5, (24, len(meta.targets.names)))
    progress = _Progress(lambda f, eta, stage: None, None, 600.0)

    def fit(views):
        torch.manual_seed(0)
        return _fit_cnn_gd(
            lambda: load_model(ckpt / "model.safetensors", meta),
            meta,
            images,
            Y,
            CalibrationOptions(gd_epochs=3),
            progress,
            0.0,
            1.0,
            600.0,
            views,
        )

    same = RotatedViews(np.stack([images] * 3), np.stack([Y] * 3), (-5.0, 0.0, 5.0), -1, {"sign": -1})
    turned = RotatedViews(
        np.stack([np.rot90(images, 1, (1, 2)), images, np.rot90(images, -1, (1, 2))]),
        np.stack([-Y, Y, Y[:, ::-1]]),
        (-5.0, 0.0, 5.0),
        -1,
        {"sign": -1},
    )
    cfg_0, ten_0 = fit(None)
    cfg_s, ten_s = fit(same)
    cfg_t, ten_t = fit(turned)
    last = _last_linear(load_model(ckpt / "model.safetensors", meta), meta.arch)
    assert "rotate_views" not in cfg_0 and cfg_t["rotate_views"] == {"sign": -1}
    assert all(torch.equal(ten_s[k], ten_0[k]) for k in ten_0)
    assert not torch.allclose(ten_t[f"{last}.weight"], ten_0[f"{last}.weight"])

    store = _store_with_parent(tmp_path)
    names, fr, labels = _upload(24, store, "base")
    info = store.resolve("base")
    weights = store.weights_bytes(info.name, info.version)
    cal = prepare_set(_csv(names, labels), dict(zip(names, fr)), meta)
    seen = []
    real_fit = calmod._fit_cnn
    monkeypatch.setattr(calmod, "_fit_cnn", lambda *a, **k: seen.append(k["views"]) or real_fit(*a, **k))
    opts = dict(gd_epochs=2, estimate_rotation=False, refit_all=False)
    res = calmod.calibrate(
        lambda: load_model(weights, meta), meta, load_model(weights, meta), cal, CalibrationOptions(**opts)
    )
    calmod.calibrate(
        lambda: load_model(weights, meta),
        meta,
        load_model(weights, meta),
        cal,
        CalibrationOptions(**opts, gd_rotate_deg=10.0, gd_rotate_views=3),
    )
    assert seen[0] is None and seen[1].deltas == (-10.0, 0.0, 10.0) and seen[1].sign in (1, -1)
    assert seen[1].images.shape[:2] == (3, res.fit_frames)
    # Turns onto the pin lattice: every multiple of 360 / k degrees, each with the small turns around it.
    calmod.calibrate(
        lambda: load_model(weights, meta),
        meta,
        load_model(weights, meta),
        cal,
        CalibrationOptions(**opts, gd_lattice_turns=3),
    )
    assert seen[2].deltas == (0.0, 120.0, 240.0) and seen[2].images.shape[:2] == (3, res.fit_frames)
    fit_idx, _ = calmod.split_heldout(len(cal.names), 0.25, 0)
    for i, d in enumerate(seen[2].deltas):  # each view is the fitting frames turned by its angle
        assert np.array_equal(seen[2].images[i], cal.at_rotation(d)[fit_idx])
    calmod.calibrate(
        lambda: load_model(weights, meta),
        meta,
        load_model(weights, meta),
        cal,
        CalibrationOptions(**opts, gd_lattice_turns=2, gd_rotate_deg=5.0, gd_rotate_views=3),
    )
    assert seen[3].deltas == (-5.0, 0.0, 5.0, 175.0, 180.0, 185.0)
    # A view past a whole turn is the frames at that angle less 360 (the preprocessing takes -360..360).
    views, _ = calmod.rotated_views(
        load_model(weights, meta), meta.targets, cal, fit_idx, 300.0, CalibrationOptions(gd_lattice_turns=2)
    )
    assert views.deltas == (0.0, 180.0) and np.array_equal(views.images[1], cal.at_rotation(120.0))
    for bad in ({"gd_rotate_deg": -1.0}, {"gd_rotate_deg": float("nan")}, {"gd_rotate_views": 4}):
        with pytest.raises(ValueError, match="gd_rotate"):
            CalibrationOptions(**bad)
    for bad in (1, 13, -6):
        with pytest.raises(ValueError, match="gd_lattice_turns"):
            CalibrationOptions(gd_lattice_turns=bad)
