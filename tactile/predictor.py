"""The one path from a decoded frame to contact targets in physical units.

The service (HTTP and WebSocket) and evaluation both go through :class:`Predictor`:
frame -> :func:`tactile.preprocess.preprocess` (the checkpoint's params, plus a sensor's overrides) ->
batch -> model under ``torch.inference_mode`` -> denormalise with the checkpoint's target ranges.

Distribution shift. :meth:`Predictor.shift_score` says whether a sample of frames looks like the
training data. The reference (``meta.reference``, written by the trainer with
:meth:`Predictor.build_reference`) is a PCA model of the model's embedding (``model.features``) over up
to 1000 training frames: the mean, the top 32 principal directions with their variances, and one pooled
variance for the rest; plus the distances of held-out (validation) frames. A frame's distance is its
Mahalanobis distance under that model divided by sqrt(D) (about 1 in distribution). A diagonal
(per-dimension) distance is not enough: frames unlike any training frame (noise, inverted images) can
land near the mean in every single dimension yet off the low-dimensional subspace where tactile frames'
embeddings lie (they vary in a few contact variables), which the residual term measures.

The sample's ``score`` is sqrt(n) times the distance of its *mean* embedding (:meth:`Predictor._mean_statistic`):
about 1 for n frames drawn like the training frames, whatever n, and growing like sqrt(n) times the offset for
a sensor whose frames all sit to one side of them. The score before it, the mean *frame* distance over the
held-out median, saw such a sensor only weakly: frame distances are dominated by the residual term (~95 % of a
held-out frame's squared distance for a CNN trained on cr_tactip), which a new fingertip moves only a little,
while its frames all move the mean embedding the same way. scripts/shift_real.py, a simple_cnn trained on
cr_tactip (tilt MAE 0.3-0.5 deg held out, 13 deg on franka_tactip_1), 20 random samples each: at 4 frames the old
score rated 7 franka samples in distribution, at 16 frames it flagged franka (median 1.32, threshold 1.13) but
also 3 held-out cr samples; the mean-embedding score gives franka 2.40 and held-out cr 1.02 against 1.36 at 16
frames (no held-out sample flagged at 4, 16 or 64 frames; at 4 frames 5 franka samples still pass).

Levels, calibrated from the held-out frames themselves:
- ``shifted``: the score is above ``reference["mean_embedding_null"]``: the 99th percentile of the scores of
  1000 seeded random held-out batches of the tabulated size at or above n, i.e. a held-out sample of that size
  scores this high 1 % of the time;
- ``far``: shifted, and the sample's mean frame distance (relative to the held-out median) is above the 99th
  percentile of single held-out frames', i.e. its *average* frame is farther than 99 % of individual held-out
  frames.
A reference written before the table (no ``mean_embedding_null``) is scored the old way, and says so in
``details.method``: the mean frame distance, against 2000 bootstrap held-out batches of the same size.
Embeddings for scoring are always computed in fp32 so they match the reference whatever the precision.

Serving precision and compilation (see docs/performance.md for what each buys on an AMX CPU):
- ``fp32``: the model as trained;
- ``bf16``: fp32 weights under ``torch.autocast`` (casts every weight on every call);
- ``bf16-weights``: a bf16 copy of the model fed bf16 inputs (no per-call casts; the oneDNN/AMX bf16 kernels run
  directly); the fp32 model stays for embeddings;
- ``channels_last``: NHWC activations for convolutional models (oneDNN's preferred layout);
- ``compile``: ``torch.compile`` (inductor, weights frozen) of the serving copy; compiled on the first calls.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from tactile.checkpoint import CheckpointError, CheckpointMeta, load_model, read_manifest
from tactile.preprocess import PreprocessParams, preprocess, to_tensor, validate_overrides

Precision = Literal["fp32", "bf16", "bf16-weights"]
PRECISIONS = ("fp32", "bf16", "bf16-weights")
REFERENCE_KIND = "embedding-pca-v1"
_COMPONENTS = 32  # principal directions kept; the rest is one pooled residual variance
_STD_FLOOR = 0.1  # fraction of the median per-dimension std below which a std is floored
_BOOTSTRAP = 2000


def _compact(values) -> list[float]:
    """Seven significant digits: float32 precision, without float64 digits bloating the manifest."""
    return [float(f"{float(v):.7g}") for v in values]


def _joint_module(features, head):
    from torch import cat, nn

    class Joint(nn.Module):
        def __init__(self):
            super().__init__()
            # The bound methods' modules, registered so .eval()/.to() reach them (they are the same modules).
            self.parts = nn.ModuleList(
                [
                    m
                    for m in (getattr(features, "__self__", None), getattr(head, "__self__", head))
                    if isinstance(m, nn.Module)
                ]
            )

        def forward(self, x):
            f = features(x)
            y = head(f)
            return cat([y, f.to(y.dtype)], 1)

    return Joint()


def _split(model):
    """``(features, head)`` of a model whose forward is ``head(features(x))``, or None.

    A model may say so itself (``head_from_features``); the CNNs' head is their output layer behind dropout and
    TacViT's is ``head``; tests/unit/test_models.py checks ``head(features(x)) == forward(x)`` for every registered
    architecture."""
    features = getattr(model, "features", None)
    if features is None:
        return None
    head = getattr(model, "head_from_features", None)
    if head is None and hasattr(model, "head"):
        head = model.head
    return None if head is None else (features, head)


# Sample sizes the mean-embedding statistic's held-out null is tabulated for (registration takes up to 64 frames).
NULL_SIZES = (1, 2, 4, 8, 16, 32, 64, 128, 256)


def _mean_embedding_null(emb_held: np.ndarray, ref: dict, seed: int, batches: int = 1000) -> dict[str, float]:
    """Per sample size n, the 99th percentile of :meth:`Predictor._mean_statistic` over ``batches`` random batches
    of n held-out frames (with replacement): what a sample of the training sensor scores 1 % of the time."""
    rng = np.random.default_rng(seed + 1)
    out = {}
    for n in NULL_SIZES:
        idx = rng.integers(0, len(emb_held), size=(batches, n))
        means = emb_held[idx].mean(axis=1)
        stats = np.sqrt(n) * Predictor._distances(means, ref)
        out[str(n)] = round(float(np.quantile(stats, 0.99)), 5)
    return out


def _null_threshold(null: dict, n: int) -> float:
    """The tabulated threshold of the smallest tabulated size >= n (the largest beyond the table): held-out batches'
    statistic grows slowly with n (their mean is a little off the training mean), so this errs towards in-distribution."""
    sizes = sorted(int(k) for k in null)
    at = next((k for k in sizes if k >= n), sizes[-1])
    return float(null[str(at)])


def white_fraction(images: np.ndarray) -> np.ndarray:
    """Per image, the fraction of pixels that are white (> 127): a cheap model-free image statistic."""
    imgs = np.asarray(images)
    return (imgs.reshape(len(imgs), -1) > 127).mean(axis=1)


class Predictor:
    def __init__(
        self,
        model,
        meta: CheckpointMeta,
        precision: Precision = "fp32",
        max_batch: int = 256,
        channels_last: bool = False,
        compile: bool = False,
    ):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}; got {precision!r}")
        if getattr(model, "num_targets", len(meta.targets.names)) != len(meta.targets.names):
            raise CheckpointError(
                f"the model has {model.num_targets} outputs but the meta names {len(meta.targets.names)} targets"
            )
        self.model = model.eval()
        self.meta = meta
        self.precision: Precision = precision
        self.max_batch = int(max_batch)
        self.params: PreprocessParams = meta.preprocess
        self.spec = meta.targets
        self.target_names: list[str] = list(meta.targets.names)
        self.units: dict[str, str] = dict(meta.targets.units)
        self._params_cache: dict[tuple, PreprocessParams] = {}
        self._thresholds: dict[int, tuple[float, float]] = {}
        self.channels_last = bool(channels_last)
        self.compiled = bool(compile)
        self._frame_levels: tuple[float, float, float] | None = None
        self._emb_dim: int | None = None  # the model's embedding width, seen on the first serving call
        self._ref_arrays: dict | None = None
        self._serve_model, self._input_dtype = self._serving_model()
        # The serving forward that also returns the embedding (None: the model cannot be split, see _split).
        self._joint = self._joint_model()

    def _serving_model(self):
        """The module predictions run through, and the dtype its input gets (see the module docstring)."""
        import copy

        import torch

        serve, dtype = self.model, torch.float32
        if self.precision == "bf16-weights":
            serve, dtype = copy.deepcopy(self.model).to(torch.bfloat16).eval(), torch.bfloat16
        if self.channels_last:
            if serve is self.model:
                serve = copy.deepcopy(self.model).eval()
            serve = serve.to(memory_format=torch.channels_last)
        if self.compiled:
            # Frozen weights let inductor constant-fold and prepack them for oneDNN; batch sizes vary under the
            # batcher, so the batch dimension is compiled dynamic after the first recompile.
            serve = torch.compile(serve, options={"freezing": True})
        return serve, dtype

    def _joint_model(self):
        """``x -> cat([outputs, features], 1)`` on the serving copy: the per-frame embedding distance then costs
        no second model call (the head reads the features anyway)."""
        import torch

        # The reference was fitted on fp32 embeddings, and bf16 ones move a frame's distance by up to 25 % (a test
        # model, tests/service/test_trust.py): under a bf16 precision the serving call runs the fp32 model instead, since
        # one fp32 call costs less than a bf16 call for the targets plus an fp32 one for the embedding.
        if self.precision == "fp32":
            parts = _split(self._serve_model if not self.compiled else self._uncompiled_serving())
        else:
            parts = _split(self.model)
        if parts is None:
            return None
        joint = _joint_module(*parts).eval()
        if self.compiled:
            joint = torch.compile(joint, options={"freezing": True})
        return joint

    def _uncompiled_serving(self):
        serve = self._serve_model
        return getattr(serve, "_orig_mod", serve)

    @classmethod
    def from_files(cls, weights_path: str | Path | bytes, manifest: str | Path | dict, **kw) -> Predictor:
        """``weights_path``: a model.safetensors path, its checkpoint folder, or the file's bytes."""
        meta = read_manifest(manifest)
        return cls(load_model(weights_path, meta), meta, **kw)

    # -- preprocessing ------------------------------------------------------------------------------
    def params_for(self, overrides: dict | None = None) -> PreprocessParams:
        if not overrides:
            return self.params
        try:
            key = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in overrides.items()))
            params = self._params_cache.get(key)
        except (AttributeError, TypeError):  # not a dict, or unhashable values: validate_overrides says why
            key, params = None, None
        if params is None:
            params = validate_overrides(overrides, self.params)
            if key is not None and len(self._params_cache) < 256:  # a handful of sensors; bounded anyway
                self._params_cache[key] = params
        return params

    def preprocess(self, frame: np.ndarray, overrides: dict | None = None) -> np.ndarray:
        """Decoded frame -> uint8 ``(S, S)`` model input (a sensor's overrides: bbox, thresh, circle_mask_radius)."""
        return preprocess(frame, self.params_for(overrides))

    # -- inference ----------------------------------------------------------------------------------
    def _batch(self, images) -> np.ndarray:
        arr = np.stack(images) if isinstance(images, (list, tuple)) else np.asarray(images)
        s = self.params.size
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[1:] != (s, s) or arr.dtype != np.uint8:
            raise ValueError(f"processed images must be uint8 (B, {s}, {s}), got {arr.dtype} {arr.shape}")
        return arr

    def _run(self, fn, arr: np.ndarray, precision: Precision) -> np.ndarray:
        import torch

        outs = []
        # The joint module runs on the serving copy (its dtype and layout) only at fp32; otherwise on the fp32 model.
        serving = fn is self._serve_model or (fn is self._joint and self.precision == "fp32")
        dtype = self._input_dtype if serving else torch.float32
        layout = torch.channels_last if serving and self.channels_last else torch.contiguous_format
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            for i in range(0, len(arr), self.max_batch):
                x = to_tensor(arr[i : i + self.max_batch]).to(dtype).contiguous(memory_format=layout)
                outs.append(fn(x).float().numpy())
        return np.concatenate(outs) if outs else np.empty((0, 0), np.float32)

    def predict_processed(self, images: np.ndarray | list[np.ndarray]) -> np.ndarray:
        """``(B, S, S)`` uint8 -> ``(B, T)`` float32 in the targets' units."""
        arr = self._batch(images)
        if len(arr) == 0:
            return np.empty((0, len(self.target_names)), np.float32)
        return self.spec.denormalise(self._run(self._serve_model, arr, self.precision))

    def _run_bank(self, arr: np.ndarray, adapters: list) -> np.ndarray:
        """``cat([outputs, features], 1)`` through the adapter bank (fp32, contiguous): each frame with its adapter."""
        import torch

        outs = []
        layout = torch.channels_last if self.bank.channels_last else torch.contiguous_format
        with torch.inference_mode():
            for i in range(0, len(arr), self.max_batch):
                x = to_tensor(arr[i : i + self.max_batch]).float().contiguous(memory_format=layout)
                ads = adapters[i : i + self.max_batch]
                f = self.bank.features(x, ads)
                y = self.bank.head_from_features(f, ads)
                outs.append(torch.cat([y, f.to(y.dtype)], 1).float().numpy())
        return np.concatenate(outs)

    def attach_bank(self, bank) -> None:
        """Serve calibration adapters of this model (a :class:`tactile.adapter_bank.AdapterBank` over
        ``self.model`` or :meth:`bank_parent`): frames naming an adapter in :meth:`serve_processed` go through it."""
        self.bank = bank

    bank = None

    def bank_parent(self):
        """The fp32 module an adapter bank should share: the serving copy when that is fp32 (so its channels_last
        layout serves calibrated sensors too: the 96-px tactip CNN runs a batch of five in 4.7 ms NHWC against
        9.4 ms NCHW on one core, docs/performance.md), else the model."""
        if self.precision == "fp32":
            return self._uncompiled_serving()
        return self.model

    def ensure_bank(self):
        """The attached adapter bank, made over :meth:`bank_parent` on first use."""
        if self.bank is None:
            from tactile.adapter_bank import AdapterBank

            self.attach_bank(AdapterBank(self.bank_parent(), self.meta.arch))
        return self.bank

    def serve_processed(self, images: np.ndarray | list[np.ndarray], adapters: list | None = None) -> np.ndarray:
        """``(B, S, S)`` uint8 -> ``(B, T + 1)`` float32: the targets in units, then each frame's embedding distance
        (:meth:`_distances`; NaN when the checkpoint has no usable reference). One model call where the model
        splits into features and head (every registered architecture does); otherwise a second call for the
        embedding. ``adapters``: per frame, the bank adapter it is answered with (None: this model itself); a batch
        naming any goes through the bank as a whole."""
        arr = self._batch(images)
        t = len(self.target_names)
        if len(arr) == 0:
            return np.empty((0, t + 1), np.float32)
        ref = self.reference
        if adapters is not None and any(a is not None for a in adapters):
            if self.bank is None:
                raise CheckpointError("frames name adapters but no adapter bank is attached to this model")
            both = self._run_bank(arr, list(adapters))
            out, emb = both[:, :t], both[:, t:]
        elif self._joint is not None:
            both = self._run(self._joint, arr, "fp32")
            out, emb = both[:, :t], both[:, t:]
        else:
            out = self._run(self._serve_model, arr, self.precision)
            emb = self.embed_processed(arr) if ref is not None else None
        if emb is not None:
            self._emb_dim = int(emb.shape[1])
        if ref is not None and emb is not None and emb.shape[1] == ref["dim"]:
            dist = self._distances(emb, self._reference_arrays()).astype(np.float32)
        else:
            dist = np.full(len(arr), np.nan, np.float32)
        return np.concatenate([self.spec.denormalise(out), dist[:, None]], 1)

    def _reference_arrays(self) -> dict:
        """The reference's PCA model as arrays, converted once (from the manifest's lists it is ~8000 numbers,
        whose conversion cost more than the distance itself on every call)."""
        if self._ref_arrays is None:
            ref = self.reference
            self._ref_arrays = {
                "mean": np.asarray(ref["mean"], np.float64),
                "components": np.asarray(ref["components"], np.float64).reshape(-1, int(ref["dim"])),
                "variances": np.asarray(ref["variances"], np.float64),
                "residual_variance": float(ref["residual_variance"]),
            }
        return self._ref_arrays

    @property
    def reference(self) -> dict | None:
        """The checkpoint's distribution-shift reference, or None when it has none this code understands."""
        ref = self.meta.reference
        return ref if ref and ref.get("kind") == REFERENCE_KIND else None

    def reference_problem(self) -> str | None:
        """Why per-frame distribution-shift scores are unavailable, or None when they are available."""
        ref = self.meta.reference
        if not ref:
            return "this checkpoint carries no distribution-shift reference (meta.reference); retrain or re-export it"
        if ref.get("kind") != REFERENCE_KIND:
            return f"this checkpoint's reference is of kind {ref.get('kind')!r}; this service reads {REFERENCE_KIND!r}"
        if self._reference_dim_mismatch():
            return f"the reference has {ref['dim']} embedding dims but the model gives another number"
        return None

    def _reference_dim_mismatch(self) -> bool:
        ref = self.reference
        return ref is not None and self._emb_dim is not None and self._emb_dim != int(ref["dim"])

    def frame_levels(self) -> tuple[float, float, float]:
        """(held-out median distance, shifted-above, far-above) for one frame's score (its distance / that median).

        ``shifted``: above the 99th percentile of held-out frames' scores (1 % of held-out frames score higher);
        ``far``: above every held-out frame's score."""
        if self._frame_levels is None:
            held = np.asarray(self.reference["heldout_distances"], np.float64)
            med = float(np.median(held))
            rel = held / med
            self._frame_levels = (med, float(np.quantile(rel, 0.99)), float(rel.max()))
        return self._frame_levels

    def predict(self, frames: list[np.ndarray], overrides: dict | None = None) -> np.ndarray:
        return self.predict_processed([self.preprocess(f, overrides) for f in frames])

    def to_dicts(self, values: np.ndarray) -> list[dict[str, float]]:
        return [{n: float(v) for n, v in zip(self.target_names, row)} for row in np.atleast_2d(values)]

    def warmup(self, batch_sizes=(1, 8)) -> None:
        s = self.params.size
        for b in batch_sizes:
            self.serve_processed(np.zeros((b, s, s), np.uint8))  # the path the service calls

    def embed_processed(self, images) -> np.ndarray:
        """``model.features`` of processed images, ``(B, D)`` float32 (fp32, to match the reference)."""
        return self._run(self.model.features, self._batch(images), "fp32")

    # -- distribution shift -------------------------------------------------------------------------
    def build_reference(
        self,
        train_images: np.ndarray,
        heldout_images: np.ndarray | None = None,
        max_frames: int = 1000,
        seed: int = 0,
        components: int = _COMPONENTS,
    ) -> dict:
        """Embedding statistics of training frames and distances of held-out frames (see module doc)."""
        rng = np.random.default_rng(seed)
        train = np.asarray(train_images)
        if len(train) < 2:
            raise ValueError("a distribution-shift reference needs at least 2 training frames")
        if len(train) > max_frames:
            train = train[np.sort(rng.choice(len(train), max_frames, replace=False))]
        source = "val"
        held = None if heldout_images is None else np.asarray(heldout_images)
        if held is None or len(held) == 0:
            held, source = train, "train"  # no held-out frames: optimistic, and recorded as such
        elif len(held) > max_frames:
            held = held[np.sort(rng.choice(len(held), max_frames, replace=False))]
        emb = self.embed_processed(train).astype(np.float64)
        n, dim = emb.shape
        mean = emb.mean(0)
        std = emb.std(0)
        std = np.maximum(std, _STD_FLOOR * float(np.median(std)) + 1e-12)
        # Principal directions of the training embeddings: tactile frames vary in a few contact variables, so
        # their embeddings lie near a low-dimensional subspace; what leaves it is unlike the training data.
        _, sv, vt = np.linalg.svd(emb - mean, full_matrices=False)
        var = sv**2 / max(n - 1, 1)
        k = int(min(components, n - 1, dim - 1))
        total = float(var.sum())
        floor = 1e-6 * total / dim + 1e-12
        resid = max(float(var[k:].sum()) / (dim - k), floor)
        ref = {
            "kind": REFERENCE_KIND,
            "dim": int(dim),
            "mean": _compact(mean),
            "std": _compact(std),
            "components": [_compact(row) for row in vt[:k]],
            "variances": [float(max(v, floor)) for v in var[:k]],
            "residual_variance": resid,
        }
        emb_held = self.embed_processed(held).astype(np.float64)
        d_held = self._distances(emb_held, ref)
        wf = white_fraction(train)
        ref.update(
            mean_embedding_null=_mean_embedding_null(emb_held, ref, seed),
            heldout_distances=[round(float(x), 5) for x in d_held],
            heldout_source=source,
            train_frames=int(n),
            white_fraction={"mean": float(wf.mean()), "std": float(wf.std())},
        )
        return ref

    @staticmethod
    def _distances(emb: np.ndarray, ref: dict) -> np.ndarray:
        """Per frame: Mahalanobis distance under the reference's PCA model, divided by sqrt(D) (about 1 when in distribution)."""
        c = np.asarray(emb, np.float64) - np.asarray(ref["mean"])
        v = np.asarray(ref["components"], np.float64).reshape(-1, c.shape[1])
        proj = c @ v.T
        resid = c - proj @ v
        d2 = (proj**2 / np.asarray(ref["variances"])).sum(1) + (resid**2).sum(1) / ref["residual_variance"]
        return np.sqrt(d2 / c.shape[1])

    def _levels(self, n: int, held: np.ndarray) -> tuple[float, float]:
        if n not in self._thresholds:
            med = float(np.median(held))
            rng = np.random.default_rng(n)  # seeded: the same sample size always gets the same thresholds
            means = held[rng.integers(0, len(held), size=(_BOOTSTRAP, n))].mean(axis=1) / med
            shifted = float(np.quantile(means, 0.99))
            far = max(shifted, float(np.quantile(held / med, 0.99)))
            if len(self._thresholds) < 1024:
                self._thresholds[n] = (shifted, far)
            return shifted, far
        return self._thresholds[n]

    @classmethod
    def _mean_statistic(cls, emb: np.ndarray, ref: dict) -> float:
        """sqrt(n) x the distance of the sample's mean embedding (see the module docstring): about 1 for n frames
        drawn like the training frames whatever n, growing like sqrt(n) for frames offset from them."""
        return float(np.sqrt(len(emb)) * cls._distances(emb.mean(0, keepdims=True), ref)[0])

    def shift_score(self, images_processed) -> dict:
        """How far a sample of processed frames is from the training data; see the module docstring."""
        ref = self.meta.reference
        if not ref or ref.get("kind") != REFERENCE_KIND:
            raise CheckpointError("this checkpoint carries no distribution-shift reference (meta.reference)")
        arr = self._batch(images_processed)
        if len(arr) == 0:
            raise ValueError("shift_score needs at least one frame")
        emb = self.embed_processed(arr).astype(np.float64)
        if emb.shape[1] != ref["dim"]:
            raise CheckpointError(f"reference has {ref['dim']} embedding dims but the model gives {emb.shape[1]}")
        held = np.asarray(ref["heldout_distances"], np.float64)
        med = float(np.median(held))
        d = self._distances(emb, ref)
        n = len(arr)
        mean_distance = float(d.mean() / med)
        shifted_at, far_at = self._levels(n, held)
        null = ref.get("mean_embedding_null")
        if null:
            # The sample's mean embedding against held-out batches of the same size; 'far' stays the average frame
            # being farther than 99 % of single held-out frames (a magnitude, not a sample-size effect).
            method = "mean-embedding"
            score = self._mean_statistic(emb, ref)
            shifted_at = _null_threshold(null, n)
            level = (
                "far"
                if mean_distance > far_at and score > shifted_at
                else "shifted"
                if score > shifted_at
                else "in-distribution"
            )
            thresholds = {"shifted": shifted_at, "far_mean_distance": far_at}
        else:
            method = "mean-distance (this checkpoint's reference predates the mean-embedding calibration)"
            score = mean_distance
            level = "far" if score > far_at else "shifted" if score > shifted_at else "in-distribution"
            thresholds = {"shifted": shifted_at, "far": far_at}
        z_mean = (emb.mean(0) - np.asarray(ref["mean"])) / (np.asarray(ref["std"]) / np.sqrt(n))
        wf = white_fraction(arr)
        wf_ref = ref["white_fraction"]
        wf_z = (float(wf.mean()) - wf_ref["mean"]) / (max(wf_ref["std"], 1e-6) / np.sqrt(n))
        return {
            "score": score,
            "level": level,
            "details": {
                "frames": n,
                "method": method,
                "thresholds": thresholds,
                "mean_frame_distance": mean_distance,
                "frame_distance": {
                    "mean": float(d.mean()),
                    "median": float(np.median(d)),
                    "max": float(d.max()),
                    "heldout_median": med,
                },
                "mean_embedding_z": {"rms": float(np.sqrt((z_mean**2).mean())), "max_abs": float(np.abs(z_mean).max())},
                "white_fraction": {"mean": float(wf.mean()), "train_mean": wf_ref["mean"], "z": float(wf_z)},
                "heldout_source": ref.get("heldout_source"),
            },
        }
