"""The opt-in fast serving paths (docs/performance.md): bf16 converted weights, bf16 autocast, channels-last and
torch.compile give the fp32 model's answers within bf16's precision, with the same targets, shapes and embeddings,
through the Predictor and through the service's settings."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
import torch

from service.settings import Settings
from support import SENSORS, b64, build_default_model, frames, make_checkpoint, make_settings, running
from tactile.checkpoint import read_manifest
from tactile.frames import decode_frame
from tactile.predictor import PRECISIONS, Predictor

# bf16 keeps 8 bits of mantissa (~0.4% relative per operation); a few layers compound that. Outputs are compared in
# units of each target's range, so 2% of the range is ~5x bf16's own rounding, far below any model's error.
BF16_TOL = 0.02
FP32_TOL = 1e-5  # a layout change only reorders float32 sums


# The settings must come from the test, not from the shell that runs it.
pytestmark = pytest.mark.usefixtures("no_tactile_env")


@pytest.fixture(
    scope="module",
    params=[("simple_cnn", 32, {"filters": 8, "fc_units": 32}), ("tacvit_test", 32, {})],
    ids=["simple_cnn", "tacvit_test"],
)
def checkpoint(request, tmp_path_factory):
    arch, size, cfg = request.param
    return make_checkpoint(tmp_path_factory.mktemp(arch), arch=arch, size=size, **cfg)


def _images(pred: Predictor, n: int = 12) -> np.ndarray:
    return np.stack([pred.preprocess(decode_frame(f)) for f in frames(n, seed=5)])


def _span(pred: Predictor) -> np.ndarray:
    return np.asarray([hi - lo for lo, hi in (pred.spec.ranges[n] for n in pred.target_names)])


def _load(ckpt, **kw) -> Predictor:
    return Predictor.from_files(ckpt / "model.safetensors", ckpt / "manifest.json", **kw)


@pytest.mark.parametrize(
    "kw,tol",
    [
        ({"precision": "bf16"}, BF16_TOL),
        ({"precision": "bf16-weights"}, BF16_TOL),
        ({"precision": "fp32", "channels_last": True}, FP32_TOL),
        ({"precision": "bf16-weights", "channels_last": True}, BF16_TOL),
    ],
    ids=["bf16-autocast", "bf16-weights", "fp32-channels-last", "bf16-weights-channels-last"],
)
def test_fast_variants_match_fp32_within_precision(checkpoint, kw, tol):
    ref = _load(checkpoint)
    fast = _load(checkpoint, **kw)
    imgs = _images(ref)
    a, b = ref.predict_processed(imgs), fast.predict_processed(imgs)
    assert b.shape == a.shape and b.dtype == np.float32 and np.isfinite(b).all()
    err = np.abs(b - a) / _span(ref)
    assert err.max() <= tol, f"{kw}: max deviation {err.max():.3g} of the target range"
    # The variant really runs differently (or the test would prove nothing): bf16 moves the numbers a little.
    if kw["precision"] != "fp32":
        assert err.max() > 0
    # Same targets and units, and single frames answer like batched ones.
    assert [list(d) for d in fast.to_dicts(b)] == [list(d) for d in ref.to_dicts(a)]
    one = fast.predict_processed(imgs[:1])
    assert np.abs(one - b[:1]).max() / _span(ref).min() <= tol


def test_bf16_weights_keep_fp32_embeddings_for_shift_scores(checkpoint):
    ref = _load(checkpoint)
    fast = _load(checkpoint, precision="bf16-weights", channels_last=True)
    imgs = _images(ref)
    # Embeddings come from the fp32 model whatever the serving precision, so they match the reference exactly.
    np.testing.assert_array_equal(fast.embed_processed(imgs), ref.embed_processed(imgs))
    assert fast.shift_score(imgs)["score"] == pytest.approx(ref.shift_score(imgs)["score"], rel=1e-6)
    # The serving copy is bf16, the model kept for embeddings is not touched.
    assert next(fast._serve_model.parameters()).dtype == torch.bfloat16
    assert next(fast.model.parameters()).dtype == torch.float32


def test_unknown_precision_is_refused_with_the_choices(checkpoint):
    with pytest.raises(ValueError, match="bf16-weights"):
        _load(checkpoint, precision="int4")
    assert set(PRECISIONS) == {"fp32", "bf16", "bf16-weights"}


def test_settings_read_the_fast_path_from_the_environment(monkeypatch):
    monkeypatch.setenv("TACTILE_PRECISION", "bf16-weights")
    monkeypatch.setenv("TACTILE_CHANNELS_LAST", "true")
    monkeypatch.setenv("TACTILE_TORCH_THREADS", "1")
    s = Settings()
    assert (s.precision, s.channels_last, s.compile, s.torch_threads) == ("bf16-weights", True, False, 1)
    monkeypatch.setenv("TACTILE_PRECISION", "fp8")
    with pytest.raises(ValueError, match="bf16-weights"):
        Settings()
    monkeypatch.delenv("TACTILE_PRECISION")
    monkeypatch.setenv("TACTILE_TORCH_THREADS", "0")
    with pytest.raises(ValueError):
        Settings()
    # Defaults stay the exact path: fp32 weights, channels-last layout (only reorders float32 sums), no compile.
    monkeypatch.delenv("TACTILE_TORCH_THREADS")
    monkeypatch.delenv("TACTILE_CHANNELS_LAST")
    s = Settings()
    assert (s.precision, s.channels_last, s.compile) == ("fp32", True, False)
    # One core is left to the event loop, decoding and clients; never fewer than one thread.
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert Settings().torch_threads == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert Settings().torch_threads == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    assert Settings().torch_threads == 15


def test_service_with_fast_settings_answers_like_fp32(tmp_path):
    default_dir = build_default_model(tmp_path / "default_model")
    body = {"sensor": SENSORS[0], "frames": b64(frames(6, seed=9))}
    answers = {}
    threads = torch.get_num_threads()
    try:
        for name, kw in {
            "fp32": {},
            "fast": {"precision": "bf16-weights", "channels_last": True, "torch_threads": 1},
        }.items():
            with running(make_settings(tmp_path / name, default_dir, **kw)) as c:
                r = c.post("/v1/predict", json=body)
                assert r.status_code == 200, r.text
                answers[name] = r.json()
                if name == "fast":
                    # torch's thread count is taken up by threads started after the setting (the model's thread).
                    seen = []
                    t = threading.Thread(target=lambda: seen.append(torch.get_num_threads()))
                    t.start()
                    t.join()
                    assert seen == [1]
    finally:
        torch.set_num_threads(threads)
    a, b = answers["fp32"]["predictions"], answers["fast"]["predictions"]
    assert [list(p) for p in a] == [list(p) for p in b] and len(a) == 6
    meta = read_manifest(default_dir / "manifest.json")
    for pa, pb in zip(a, b):
        for k in pa:
            lo, hi = meta.targets.ranges[k]
            assert abs(pa[k] - pb[k]) <= BF16_TOL * (hi - lo), (k, pa[k], pb[k])


@pytest.mark.slow
def test_compiled_predictor_matches_eager(checkpoint):
    """torch.compile (inductor, frozen weights) of the serving copy; slow: compiling takes tens of seconds here."""
    ref = _load(checkpoint)
    comp = _load(checkpoint, precision="bf16-weights", compile=True)
    imgs = _images(ref)
    for n in (1, 5, 12):  # several batch sizes: the batcher sends whatever is waiting
        err = np.abs(comp.predict_processed(imgs[:n]) - ref.predict_processed(imgs[:n])) / _span(ref)
        assert err.max() <= BF16_TOL
