"""One parent model shared by many calibration adapters; a batch may mix frames of different adapters.

:func:`tactile.calibration.adapt_model` applies one adapter by building a plain merged model (a full copy per
sensor). An :class:`AdapterBank` keeps one parent and, per adapter, only what differs from it, and answers a batch
whose rows each name their own adapter (or ``None``, the parent itself) in one pass of the shared trunk:

- batch norm in eval is a per-channel scale and shift: ``bn_stats`` / ``bn_params`` adapters (and ``convs`` that
  name a batch-norm layer) become a gathered ``(B, C)`` scale and shift;
- the last linear layer (``head``, ``affine`` folded into it as :func:`adapt_model` does) is a per-row weight: one
  batched matmul on the penultimate features;
- LoRA (``lora``: TacViT attention projections, the CNN's ``fc`` layers) is ``W x`` shared plus a per-row
  ``s * B[a] (A[a] x)`` by gathered batched matmuls; ranks may differ between adapters (zero padding);
- any other replaced tensor (``convs``: whole convolutions) runs that one layer once per group of rows with the
  same adapter; only that layer.

The layers an adapter touches are wrapped (:class:`_Slot`) in a structural copy of the parent whose parameters and
buffers *are* the parent's (nothing is copied; the parent object itself is never modified). A slot reads the rows'
adapters from the bank while the bank runs, and passes through otherwise. Each result equals, to float tolerance,
``adapt_model(copy of parent, arch, config, tensors, merged=True)`` on that row alone (``tests/unit/
test_adapter_bank.py``). The gathered per-row tensors of recent batch compositions are cached (cleared whenever an
adapter is added or removed).
"""

from __future__ import annotations

import copy
import threading
from collections import OrderedDict
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from tactile.calibration import (
    ADAPTER_FORMAT,
    CalibrationError,
    _bn_names,
    _last_linear,
    adapt_model,
    check_lora_fit,
    lora_pairs,
)

__all__ = ["AdapterBank"]

# Batch compositions (the tuple of the rows' adapter keys) whose gathered tensors are kept.
PLAN_CACHE = 64
# A replaced Linear weight up to this many elements is applied per row by a batched matmul (the gathered copy is
# small); a larger one runs once per group of rows with the same adapter.
BMM_MAX_ELEMENTS = 1 << 16

_BN = nn.modules.batchnorm._BatchNorm


def _nhwc(t: torch.Tensor) -> bool:
    """Laid out channels_last. A tensor with one channel (the frames, a first convolution's weight) is contiguous
    in both layouts, and its channel stride says which one it was made in: oneDNN follows that stride when it
    chooses the layout of a convolution's output."""
    return (
        t.dim() == 4
        and t.is_contiguous(memory_format=torch.channels_last)
        and (not t.is_contiguous() or (t.shape[1] == 1 and t.stride(1) == 1 and t.shape[2] * t.shape[3] > 1))
    )


def _like(t: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """``t`` on ``ref``'s device, in its dtype and memory format: a convolution an adapter replaces in a
    channels_last parent gets channels_last weights, as the parent's own layers have."""
    t = t.to(ref.device, ref.dtype)
    # .to restrides a one-channel tensor too, where .contiguous(memory_format=...) would leave it as it is
    return t.to(memory_format=torch.channels_last) if _nhwc(ref) else t


def _inner_module(m: nn.Module) -> nn.Module:
    """The model a peft ``LoraModel`` wraps (what adapter LoRA paths are relative to), else the module itself."""
    return m.model if hasattr(m, "merge_and_unload") and isinstance(getattr(m, "model", None), nn.Module) else m


def _linear_of(m: nn.Module) -> nn.Linear | None:
    """The plain Linear a LoRA path names: the module itself, or a peft LoRA layer's ``base_layer``."""
    if isinstance(m, nn.Linear):
        return m
    base = getattr(m, "base_layer", None)
    return base if isinstance(base, nn.Linear) else None


class _State:
    """What the bank and its slots share (a plain object, so the slots do not register the bank as a child)."""

    def __init__(self) -> None:
        self.entries: dict[str, dict[str, tuple]] = {}  # adapter key -> {module name: entry}
        self.nbytes: dict[str, int] = {}
        self.parent_bn: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}  # BN name -> the parent's scale, shift
        self.plans: OrderedDict[tuple, dict[str, Any]] = OrderedDict()
        self.local = threading.local()

    def rows(self) -> tuple | None:
        stack = getattr(self.local, "stack", None)
        return stack[-1] if stack else None

    def push(self, rows: tuple) -> None:
        if not hasattr(self.local, "stack"):
            self.local.stack = []
        self.local.stack.append(rows)

    def pop(self) -> None:
        self.local.stack.pop()


class _Slot(nn.Module):
    """Stands where a layer some adapter changes stood; runs each row with that row's adapter."""

    def __init__(self, name: str, inner: nn.Module, state: _State) -> None:
        super().__init__()
        self.inner = inner
        self.slot_name = name
        self._state = state

    def __getattr__(self, name: str):
        # what code reads off the layer it calls (transformers reads projection.weight.dtype, ...) is the layer's
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name == "inner":
                raise
            return getattr(self._modules["inner"], name)

    def forward(self, *args, **kwargs):
        state = self._state
        rows = state.rows()
        if rows is None:
            return self.inner(*args, **kwargs)
        plan = state.plans.get(rows)
        if plan is None:
            plan = state.plans[rows] = {}
            while len(state.plans) > PLAN_CACHE:
                state.plans.popitem(last=False)
        prep = plan.get(self.slot_name, False)
        if prep is False:
            with torch.inference_mode(False), torch.no_grad():
                prep = plan[self.slot_name] = self._prepare(rows)
        if prep is None:  # no row of this batch changes this layer
            return self.inner(*args, **kwargs)
        return prep[0](self, prep[1], args, kwargs)

    # ------------------------------------------------------------------------------------------ plans

    def _prepare(self, rows: tuple):
        state = self._state
        got = [state.entries[a].get(self.slot_name) if a is not None else None for a in rows]
        if all(e is None for e in got):
            return None
        if any(e is not None and e[0] == "bn" for e in got):
            scale0, shift0 = state.parent_bn[self.slot_name]
            scale = torch.stack([e[1] if e is not None else scale0 for e in got])
            shift = torch.stack([e[2] if e is not None else shift0 for e in got])
            return (_run_bn, (scale, shift))
        n = len(rows)
        shared = [i for i in range(n) if got[i] is None or got[i][0] == "lowrank"]
        full_rows = [i for i in range(n) if got[i] is not None and got[i][0] == "full"]
        lr_rows = [i for i in shared if got[i] is not None]
        lowrank = None
        if lr_rows:
            rmax = max(got[i][1].shape[1] for i in lr_rows)
            a_t = torch.stack([F.pad(got[i][1], (0, rmax - got[i][1].shape[1])) for i in lr_rows])  # (b, in, r)
            b_t = torch.stack([F.pad(got[i][2], (0, 0, 0, rmax - got[i][2].shape[0])) for i in lr_rows])  # (b, r, out)
            # positions of the low-rank rows within the shared rows (None: all of them)
            pos = None if len(lr_rows) == len(shared) else torch.tensor([shared.index(i) for i in lr_rows])
            lowrank = (pos, a_t, b_t)
        pieces = []  # (row indices, how) in the order their outputs are concatenated
        if shared:
            pieces.append((shared, ("shared", lowrank)))
        if full_rows:
            lin = isinstance(self.inner, nn.Linear)
            if lin and self.inner.weight.numel() <= BMM_MAX_ELEMENTS:
                w = torch.stack([got[i][1]["weight"] for i in full_rows])
                b = torch.stack([got[i][1]["bias"] for i in full_rows]) if self.inner.bias is not None else None
                pieces.append((full_rows, ("bmm", (w, b))))
            else:
                groups: dict[int, list[int]] = {}
                for i in full_rows:
                    groups.setdefault(id(got[i]), []).append(i)
                for idx in groups.values():
                    pieces.append((idx, ("group", got[idx[0]][1])))
        order = [i for idx, _ in pieces for i in idx]
        inverse = None
        if order != list(range(n)):
            inverse = torch.empty(n, dtype=torch.long)
            inverse[torch.tensor(order)] = torch.arange(n)
        index = [None if len(idx) == n else torch.tensor(idx) for idx, _ in pieces]
        # each piece with the rows' adapters it runs (what layers inside this one see while it runs a subset)
        subs = [tuple(rows[i] for i in idx) for idx, _ in pieces]
        return (_run_pieces, ([(ix, how, sub) for ix, (_, how), sub in zip(index, pieces, subs)], inverse))


def _run_bn(slot: _Slot, prep, args, kwargs):
    (x,) = args
    scale, shift = prep
    view = (x.shape[0], x.shape[1]) + (1,) * (x.dim() - 2)
    # out= keeps x's memory format: addcmul's own output would follow the (B, C, 1, 1) shift and come back
    # NCHW from an NHWC (channels_last) input, and the next pooling then runs ~5x slower on the mixed layout
    if x.dtype == scale.dtype:
        return torch.addcmul(shift.view(view), x, scale.view(view), out=torch.empty_like(x))
    xf = x.float()  # as batch norm on bf16 does
    return torch.addcmul(shift.view(view), xf, scale.view(view), out=torch.empty_like(xf)).to(x.dtype)


def _lowrank(x: torch.Tensor, a_t: torch.Tensor, b_t: torch.Tensor) -> torch.Tensor:
    b = x.shape[0]
    x2 = x.reshape(b, -1, x.shape[-1])
    y = torch.bmm(torch.bmm(x2, a_t), b_t)
    return y.reshape(*x.shape[:-1], b_t.shape[-1])


def _rows_of(t: torch.Tensor, ix: torch.Tensor) -> torch.Tensor:
    """``t.index_select(0, ix)`` in ``t``'s memory format (index_select itself returns NCHW from NHWC)."""
    if _nhwc(t):
        return t.permute(0, 2, 3, 1).index_select(0, ix).permute(0, 3, 1, 2)
    return t.index_select(0, ix)


def _slice(v, ix):
    return _rows_of(v, ix) if isinstance(v, torch.Tensor) else v


def _run_pieces(slot: _Slot, prep, args, kwargs):
    pieces, inverse = prep
    inner = slot.inner
    outs = []
    n = args[0].shape[0]
    for ix, (what, data), sub_rows in pieces:
        if ix is None:
            a, kw = args, kwargs
        else:
            a = tuple(_slice(v, ix) if isinstance(v, torch.Tensor) and v.shape[:1] == (n,) else v for v in args)
            kw = {
                k: _slice(v, ix) if isinstance(v, torch.Tensor) and v.shape[:1] == (n,) else v
                for k, v in kwargs.items()
            }
        if what == "shared":
            if ix is None:
                y = inner(*a, **kw)
            else:
                slot._state.push(sub_rows)
                try:
                    y = inner(*a, **kw)
                finally:
                    slot._state.pop()
            if data is not None:
                pos, a_t, b_t = data
                x = a[0]
                if pos is None and y.dtype == a_t.dtype and x.dtype == a_t.dtype:
                    n_rows = x.shape[0]
                    x2 = x.reshape(n_rows, -1, x.shape[-1])
                    y = torch.baddbmm(y.reshape(n_rows, -1, y.shape[-1]), torch.bmm(x2, a_t), b_t).reshape(y.shape)
                else:
                    # under autocast (y in bf16) the low-rank term stays in the adapter's precision and the sum is
                    # rounded once, as the merged layer's output is; rounding x A and B (x A) apart costs ~3x more
                    with torch.autocast(x.device.type, enabled=False):
                        xs = x if pos is None else x.index_select(0, pos)
                        delta = _lowrank(xs.to(a_t.dtype), a_t, b_t)
                        yf = y.to(delta.dtype)
                        yf = yf + delta if pos is None else yf.index_add(0, pos, delta)
                    y = yf.to(y.dtype)
        elif what == "bmm":
            w, b = data
            x = a[0]
            x2 = x.reshape(x.shape[0], -1, x.shape[-1])
            y = torch.bmm(x2, w.transpose(1, 2))
            if b is not None:
                y = y + b.unsqueeze(1).to(y.dtype)
            y = y.reshape(*x.shape[:-1], w.shape[1])
        else:
            tensors = data
            slot._state.push(sub_rows)
            try:
                if isinstance(inner, nn.Conv2d) and set(tensors) <= {"weight", "bias"}:
                    y = inner._conv_forward(a[0], tensors["weight"], tensors.get("bias", inner.bias))
                else:
                    y = torch.func.functional_call(inner, tensors, a, kw)
            finally:
                slot._state.pop()
        outs.append(y)
    if len(outs) == 1 and inverse is None:
        return outs[0]
    if not all(isinstance(o, torch.Tensor) for o in outs):
        raise TypeError(f"layer {slot.slot_name!r} returns {type(outs[0]).__name__}; a mixed batch needs tensors")
    dtype = outs[0].dtype
    y = torch.cat([o.to(dtype) for o in outs])
    return y if inverse is None else _rows_of(y, inverse)


class AdapterBank(nn.Module):
    """A parent model shared by many adapters; a batch may mix frames of different adapters.

    ``parent`` is put in eval mode and never changed (its parameters and buffers are shared, not copied); ``arch``
    is its architecture name (what :func:`adapt_model` takes). Serving only: the bank stays in eval mode.
    ``add``/``remove`` and the forward passes take one lock, so an adapter changes between batches, never inside one.
    """

    def __init__(self, parent: nn.Module, arch: str):
        super().__init__()
        parent.eval()
        self.arch = arch
        self.num_targets = parent.num_targets
        # A structural copy: every parameter and buffer is the parent's own tensor (memo), the modules are new, so
        # wrapping a layer here leaves the parent untouched.
        memo = {id(t): t for t in [*parent.parameters(), *parent.buffers()]}
        self.model = copy.deepcopy(parent, memo).eval()
        self._state = _State()
        self._lock = threading.RLock()
        self._modules_by_name = dict(self.model.named_modules())
        self._names = {id(m): n for n, m in self._modules_by_name.items()}
        self._sd = self.model.state_dict(keep_vars=True)
        self._parent_ptrs = {t.data_ptr() for t in self._sd.values()}
        self._last = _last_linear(self.model, arch)
        self._bn = _bn_names(self.model)
        # a channels_last parent wants its input in that layout too (what a caller asks before it builds the batch)
        self.channels_last = any(_nhwc(p) for p in parent.parameters())

    def train(self, mode: bool = True):
        if mode:
            raise RuntimeError("an AdapterBank serves in eval mode only")
        return super().train(False)

    # ------------------------------------------------------------------------------------------ adapters

    def keys(self) -> list[str]:
        return list(self._state.entries)

    def nbytes(self, key: str) -> int:
        """Bytes of the tensors this adapter holds (its per-layer scale/shift, LoRA factors, replaced tensors)."""
        return self._state.nbytes[key]

    def remove(self, key: str) -> None:
        with self._lock:
            del self._state.entries[key]
            del self._state.nbytes[key]
            self._state.plans.clear()
            self._sync_slots()

    def add(self, key: str, config: dict, tensors: dict[str, torch.Tensor]) -> None:
        """Add (or replace) an adapter; checks as :func:`adapt_model` does and raises its ``CalibrationError``."""
        entries = self._entries(config, dict(tensors or {}))
        size = 0
        for e in entries.values():
            for t in e[1:]:
                ts = t.values() if isinstance(t, dict) else [t]
                # a tensor of the parent's kept beside a replaced one (a Linear's bias when only its weight is
                # replaced) costs nothing more
                size += sum(v.numel() * v.element_size() for v in ts if v.data_ptr() not in self._parent_ptrs)
        with self._lock:
            self._state.entries[key] = entries
            self._state.nbytes[key] = size
            self._state.plans.clear()
            self._sync_slots()

    def _sync_slots(self) -> None:
        needed = {n for entries in self._state.entries.values() for n in entries}
        for name, module in self._modules_by_name.items():
            if not name:
                continue
            parent_name, _, child = name.rpartition(".")
            holder = self._modules_by_name[parent_name]
            current = holder._modules[child]
            if name in needed and not isinstance(current, _Slot):
                holder._modules[child] = _Slot(name, module, self._state)
            elif name not in needed and isinstance(current, _Slot):
                holder._modules[child] = module

    def _entries(self, config: dict, tensors: dict) -> dict[str, tuple]:
        """Per changed layer of the parent, what this adapter makes of it, in :func:`adapt_model`'s order:
        ("bn", scale, shift) | ("lowrank", A^T (in, r), (s B)^T (r, out)) | ("full", {tensor name: tensor})."""
        if config.get("format") != ADAPTER_FORMAT:
            raise CalibrationError(
                f"adapter format {config.get('format')!r} is not supported (this code reads {ADAPTER_FORMAT})"
            )
        sd = self._sd
        over: dict[str, torch.Tensor] = {}  # state_dict key -> the adapter's value

        def take(k: str) -> None:
            if k not in tensors:
                raise CalibrationError(f"adapter lacks tensor {k!r}")
            if k not in sd or tuple(tensors[k].shape) != tuple(sd[k].shape):
                raise CalibrationError(f"adapter tensor {k!r} does not fit the parent")
            over[k] = _like(tensors.pop(k).detach(), sd[k])

        if config.get("bn_stats"):
            for bn in self._bn:
                for stat in ("running_mean", "running_var"):
                    k = f"{bn}.{stat}"
                    if k not in tensors:
                        raise CalibrationError(f"adapter lacks tensor {k!r}")
                    if tuple(tensors[k].shape) != tuple(sd[k].shape):
                        raise CalibrationError(
                            f"adapter tensor {k!r} has shape {tuple(tensors[k].shape)}, expected {tuple(sd[k].shape)}"
                        )
                    over[k] = _like(tensors.pop(k).detach(), sd[k])
        if config.get("bn_params"):
            for bn in self._bn:
                for part in ("weight", "bias"):
                    take(f"{bn}.{part}")
        for conv in config.get("convs") or []:
            for k in [k for k in sd if k.startswith(conv + ".")]:
                take(k)
        lowrank: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}  # module name -> (A^T, (sB)^T)
        if config.get("lora"):
            lowrank = self._lora(
                config["lora"], {k: tensors.pop(k) for k in [k for k in tensors if k.startswith("lora.")]}
            )
            for name in list(lowrank):
                wkey = self._weight_key(name)
                if wkey in over:  # the layer is replaced as a whole too: the delta goes on the replacement
                    a_t, b_t = lowrank.pop(name)
                    over[wkey] = over[wkey] + (a_t @ b_t).T.to(over[wkey].dtype)
        last = self._last
        if config.get("head"):
            for part in ("weight", "bias"):
                k = f"{last}.{part}"
                if k not in tensors or tuple(tensors[k].shape) != tuple(sd[k].shape):
                    raise CalibrationError(f"adapter tensor {k!r} is missing or has the wrong shape")
                over[k] = _like(tensors.pop(k).detach(), sd[k])
            lowrank.pop(last, None)  # adapt_model copies the head over whatever LoRA merged into it
        if config.get("affine"):
            w, b = tensors.pop("affine.weight", None), tensors.pop("affine.bias", None)
            t = self.num_targets
            if w is None or b is None or tuple(w.shape) != (t, t) or tuple(b.shape) != (t,):
                raise CalibrationError(f"adapter affine map must be affine.weight ({t}, {t}) and affine.bias ({t},)")
            wk, bk = f"{last}.weight", f"{last}.bias"
            cur_w = over.get(wk, sd[wk].detach())
            if last in lowrank:
                a_t, b_t = lowrank.pop(last)
                cur_w = cur_w + (a_t @ b_t).T
            cur_b = over.get(bk, sd[bk].detach())
            w = w.detach().to(cur_w.device, cur_w.dtype)
            over[wk] = w @ cur_w
            over[bk] = w @ cur_b + b.detach().to(cur_b.device, cur_b.dtype)
        if tensors:
            raise CalibrationError(f"adapter has tensors this configuration does not use: {sorted(tensors)[:3]}")
        return self._classify(over, lowrank)

    def _weight_key(self, name: str) -> str:
        lin = _linear_of(self._modules_by_name[name])
        return f"{self._names[id(lin)]}.weight"

    def _lora(self, lora: dict, tensors: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Stored peft LoRA tensors -> {module name: (A^T, (alpha / r * B)^T)}, checked as ``_merge_lora_tensors``."""
        module = _inner_module(self._modules_by_name[lora.get("module", "encoder")])
        scale = float(lora["alpha"]) / float(lora["r"])
        pairs = lora_pairs(tensors)
        out = {}
        for path, ab in pairs.items():
            # by name in the unwrapped tree (a layer another adapter changes is a _Slot in the live one)
            prefix = self._names[id(module)]
            target = self._modules_by_name.get(f"{prefix}.{path}" if prefix else path)
            if target is None:
                raise CalibrationError(f"adapter LoRA tensors name {path!r}, which the parent does not have")
            lin = _linear_of(target)
            check_lora_fit(path, lin, ab, lora["r"])
            a, b = ab["lora_A"], ab["lora_B"]
            w = lin.weight
            a_t = a.detach().to(w.device, w.dtype).T.contiguous()
            b_t = (scale * b.detach().to(w.device, w.dtype)).T.contiguous()
            out[self._names[id(target)]] = (a_t, b_t)
        return out

    def _classify(self, over: dict, lowrank: dict) -> dict[str, tuple]:
        entries: dict[str, tuple] = {n: ("lowrank", a_t, b_t) for n, (a_t, b_t) in lowrank.items()}
        owned: dict[str, dict[str, torch.Tensor]] = {}
        for k, v in over.items():
            owner, _, leaf = k.rpartition(".")
            owned.setdefault(owner, {})[leaf] = v
        for owner, parts in owned.items():
            m = self._modules_by_name[owner]
            if (
                isinstance(m, _BN)
                and m.track_running_stats
                and set(parts)
                <= {
                    "weight",
                    "bias",
                    "running_mean",
                    "running_var",
                    "num_batches_tracked",
                }
            ):
                entries[owner] = ("bn", *self._bn_affine(owner, parts))
                if owner not in self._state.parent_bn:
                    self._state.parent_bn[owner] = self._bn_affine(owner, {})
            elif isinstance(m, nn.Linear):
                full = {"weight": parts.get("weight", m.weight.detach())}
                if m.bias is not None:
                    full["bias"] = parts.get("bias", m.bias.detach())
                entries[owner] = ("full", full)
            else:
                entries[owner] = ("full", {k: v for k, v in parts.items() if k != "num_batches_tracked"} or parts)
        return entries

    def _bn_affine(self, name: str, parts: dict) -> tuple[torch.Tensor, torch.Tensor]:
        m = self._modules_by_name[name]
        mean = parts.get("running_mean", m.running_mean).detach().float()
        var = parts.get("running_var", m.running_var).detach().float()
        ones = torch.ones_like(mean)
        w = parts.get("weight", m.weight.detach() if m.weight is not None else ones).float()
        b = parts.get("bias", m.bias.detach() if m.bias is not None else torch.zeros_like(mean)).float()
        scale = w * torch.rsqrt(var + m.eps)
        return scale.contiguous(), (b - mean * scale).contiguous()

    # ------------------------------------------------------------------------------------------ serving

    def _run(self, fn, x: torch.Tensor, adapters) -> torch.Tensor:
        rows = tuple(adapters)
        if len(rows) != x.shape[0]:
            raise ValueError(f"{len(rows)} adapter keys for a batch of {x.shape[0]} frames")
        with self._lock:
            unknown = [a for a in rows if a is not None and a not in self._state.entries]
            if unknown:
                raise KeyError(f"no adapter {unknown[0]!r} in this bank")
            self._state.push(rows)
            try:
                return fn(x)
            finally:
                self._state.pop()

    def forward(self, x: torch.Tensor, adapters: list[str | None]) -> torch.Tensor:
        """``(B, 1, S, S)`` -> ``(B, T)``; row i through adapter ``adapters[i]`` (``None``: the parent)."""
        return self._run(self.model, x, adapters)

    def features(self, x: torch.Tensor, adapters: list[str | None]) -> torch.Tensor:
        """What ``model.features(x)`` gives, row i through adapter ``adapters[i]``."""
        return self._run(self.model.features, x, adapters)

    def head_from_features(self, f: torch.Tensor, adapters: list[str | None]) -> torch.Tensor:
        """The head on :meth:`features` (for a caller that needs both and runs the trunk once)."""
        head = getattr(self.model, "head_from_features", None) or self.model.head
        return self._run(head, f, adapters)


def random_cnn_adapter(model, kind: str, seed: int) -> tuple[dict, dict]:
    """(config, tensors) of one CNN adapter of ``kind`` (``+``-joined parts: bn_stats, bn_params, convs (the last
    convolution) or all-convs, lora, head, affine) on ``model``, random but plausible: what timing needs, since the
    cost of an adapter does not depend on its values (``timing`` and bench/adapters.py)."""
    g = torch.Generator().manual_seed(seed)
    parts = set(kind.split("+"))
    cfg: dict = {"format": ADAPTER_FORMAT, "kind": "cnn"}
    ten: dict = {}
    if "bn_stats" in parts:
        cfg["bn_stats"] = True
        for n in _bn_names(model):
            c = model.get_submodule(n).num_features
            ten[f"{n}.running_mean"] = torch.randn(c, generator=g) * 0.1
            ten[f"{n}.running_var"] = torch.rand(c, generator=g) + 0.5
    if "bn_params" in parts:
        cfg["bn_params"] = True
        for n in _bn_names(model):
            c = model.get_submodule(n).num_features
            ten[f"{n}.weight"] = 1 + 0.1 * torch.randn(c, generator=g)
            ten[f"{n}.bias"] = 0.1 * torch.randn(c, generator=g)
    if "convs" in parts or "all-convs" in parts:  # the last convolution, or every one (CalibrationOptions.gd_convs)
        convs = [n for n, m in model.named_modules() if isinstance(m, torch.nn.Conv2d)]
        cfg["convs"] = convs if "all-convs" in parts else convs[-1:]
        for conv in cfg["convs"]:
            for k, v in model.get_submodule(conv).state_dict().items():
                ten[f"{conv}.{k}"] = v * (1 + 0.1 * torch.randn(v.shape, generator=g))
    if "lora" in parts:
        cfg["lora"] = {"r": 8, "alpha": 16, "module": "fc", "targets": ["1", "4"]}
        for t in ("1", "4"):
            lin = model.fc.get_submodule(t)
            ten[f"lora.model.{t}.lora_A.calibration.weight"] = 0.1 * torch.randn(8, lin.in_features, generator=g)
            ten[f"lora.model.{t}.lora_B.calibration.weight"] = 0.1 * torch.randn(lin.out_features, 8, generator=g)
    if "head" in parts:
        cfg["head"] = True
        w = model.out.weight.detach()
        ten["out.weight"] = w + 0.05 * torch.randn(w.shape, generator=g)
        ten["out.bias"] = 0.05 * torch.randn(w.shape[0], generator=g)
    if "affine" in parts:
        cfg["affine"] = True
        t = model.num_targets
        ten["affine.weight"] = torch.eye(t) + 0.1 * torch.randn(t, t, generator=g)
        ten["affine.bias"] = 0.1 * torch.randn(t, generator=g)
    return cfg, ten


def random_lora_adapter(model, r: int, seed: int) -> tuple[dict, dict]:
    """A random TacViT LoRA adapter: rank ``r`` on every q/k/v projection, plus a new head layer and an affine map."""
    g = torch.Generator().manual_seed(seed)
    cfg = {"format": ADAPTER_FORMAT, "kind": "lora", "lora": {"r": r, "alpha": 2 * r}, "head": True, "affine": True}
    ten = {}
    for n, m in _inner_module(model.encoder).named_modules():
        if n.endswith(("q_proj", "k_proj", "v_proj")) and not n.endswith("base_layer"):
            lin = _linear_of(m)
            ten[f"lora.model.{n}.lora_A.calibration.weight"] = 0.05 * torch.randn(r, lin.in_features, generator=g)
            ten[f"lora.model.{n}.lora_B.calibration.weight"] = 0.05 * torch.randn(lin.out_features, r, generator=g)
    name = _last_linear(model, "tacvit")
    last = model.get_submodule(name)
    ten[f"{name}.weight"] = last.weight.detach() + 0.05 * torch.randn(last.weight.shape, generator=g)
    ten[f"{name}.bias"] = last.bias.detach().clone()
    t = model.num_targets
    ten["affine.weight"] = torch.eye(t) + 0.1 * torch.randn(t, t, generator=g)
    ten["affine.bias"] = 0.1 * torch.randn(t, generator=g)
    return cfg, ten


def timing(repeats: int = 300, threads: int = 2) -> list[dict]:
    """One uncalibrated parent against a bank of five adapters on a mixed batch of five (one frame per adapter),
    for simple_cnn_lite at 64 px and a tiny TacViT; ms per batch (median of ``repeats``). Not a test: prints."""
    import time

    from tactile.models import create_model

    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    out = []

    def medians(fns: list) -> list[float]:
        """Median ms of each, the calls interleaved (a busy box slows them alike, not one more than another)."""
        for fn in fns:
            for _ in range(10):
                fn()
        ts: list[list[float]] = [[] for _ in fns]
        for _ in range(repeats):
            for j, fn in enumerate(fns):
                t0 = time.perf_counter()
                fn()
                ts[j].append(time.perf_counter() - t0)
        return [sorted(t)[len(t) // 2] * 1e3 for t in ts]

    cases = [
        ("simple_cnn_lite", 64, {}, "bn_stats+affine", random_cnn_adapter),
        ("simple_cnn_lite", 64, {}, "bn_stats+head", random_cnn_adapter),
        ("simple_cnn_lite", 64, {}, "bn_stats+bn_params+convs+lora+head+affine", random_cnn_adapter),
        ("simple_cnn_lite", 96, {}, "bn_stats+bn_params+convs+lora+head+affine", random_cnn_adapter),
        ("simple_cnn_lite", 96, {}, "bn_stats+bn_params+all-convs+lora+head+affine", random_cnn_adapter),
        ("tacvit_test", 32, {"lora_r": 0}, "lora r=4 + head + affine", random_lora_adapter),
        ("tacvit_ti16_128", 128, {"lora_r": 0, "num_layers": 4}, "lora r=4 + head + affine", random_lora_adapter),
    ]
    for arch, size, extra, kind, make in cases:
        torch.manual_seed(0)
        parent = create_model(arch, num_targets=6, image_size=size, **extra).eval()
        bank = AdapterBank(parent, arch)
        keys = [f"tip{i}" for i in range(5)]
        merged = []
        bank_args = {}
        for k in keys:
            seed = len(bank_args)
            cfg, ten = make(parent, kind, seed) if make is random_cnn_adapter else make(parent, 4, seed)
            bank_args[k] = (cfg, {n: v.clone() for n, v in ten.items()})
            bank.add(k, cfg, ten)
            merged.append(adapt_model(copy.deepcopy(parent), arch, cfg, {n: v.clone() for n, v in ten.items()}))
        x = torch.rand(5, 1, size, size, generator=g)
        # a CNN also as the service serves it by default: channels_last (TACTILE_CHANNELS_LAST), the bank over it
        cnn = make is random_cnn_adapter
        parent_cl = copy.deepcopy(parent).to(memory_format=torch.channels_last).eval() if cnn else None
        bank_cl = AdapterBank(parent_cl, arch) if cnn else None
        if cnn:
            for k in keys:
                bank_cl.add(k, *bank_args[k])
        with torch.inference_mode():
            t_parent, t_bank, t_none, t_miss, t_five, *t_cl = medians(
                [
                    lambda: parent(x),
                    lambda: bank(x, keys),
                    lambda: bank(x, [None] * 5),
                    lambda: (bank._state.plans.clear(), bank(x, keys)),
                    lambda: [m(x[i : i + 1]) for i, m in enumerate(merged)],
                ]
                + ([lambda: parent_cl(x), lambda: bank_cl(x, keys)] if cnn else [])
            )
        label = arch if not extra.get("num_layers") else f"{arch} ({extra['num_layers']} layers)"
        row = {
            "model": f"{label} @ {size} px",
            "adapters": kind,
            "parent_ms": round(t_parent, 3),
            "bank_mixed_ms": round(t_bank, 3),
            "ratio": round(t_bank / t_parent, 2),
            "bank_all_parent_ms": round(t_none, 3),
            "bank_mixed_uncached_ms": round(t_miss, 3),
            "five_merged_models_ms": round(t_five, 3),
        }
        if t_cl:
            row.update(
                parent_nhwc_ms=round(t_cl[0], 3),
                bank_mixed_nhwc_ms=round(t_cl[1], 3),
                ratio_nhwc=round(t_cl[1] / t_cl[0], 2),
            )
        out.append(row)
        print(row, flush=True)
    return out


if __name__ == "__main__":
    import sys

    timing(threads=int(sys.argv[1]) if len(sys.argv) > 1 else 2)
