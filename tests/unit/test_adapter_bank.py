"""AdapterBank: a mixed batch through one parent and many adapters equals each adapter merged into a plain model
(tactile.calibration.adapt_model) row by row, for every adapter kind; the parent is never changed."""

from __future__ import annotations

import copy

import pytest
import torch

from tactile.adapter_bank import AdapterBank, _Slot
from tactile.calibration import CalibrationError, _bn_names, adapt_model
from tactile.models import create_model

ATOL = 1e-5


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _cnn(seed=0):
    """A tiny simple_cnn_lite with non-trivial batch-norm statistics (a fresh one has mean 0, var 1)."""
    torch.manual_seed(seed)
    m = create_model("simple_cnn_lite", num_targets=6, image_size=32, filters=4, fc_units=16).eval()
    with torch.no_grad():
        for n in _bn_names(m):
            bn = m.get_submodule(n)
            bn.running_mean.normal_(0, 0.1)
            bn.running_var.uniform_(0.5, 1.5)
            bn.weight.uniform_(0.8, 1.2)
            bn.bias.normal_(0, 0.1)
        m.out.weight.mul_(10.0)  # outputs of O(1), as a trained model's are
    return m


def _vit(seed=0, **kw):
    torch.manual_seed(seed)
    return create_model("tacvit_test", num_targets=6, **{"lora_r": 0, **kw}).eval()


def _cnn_adapter(m, kinds: set[str], g: torch.Generator) -> tuple[dict, dict]:
    cfg = {"format": 1, "kind": "cnn"}
    ten = {}
    bns = _bn_names(m)
    sd = m.state_dict()
    if "bn_stats" in kinds:
        cfg["bn_stats"] = True
        for n in bns:
            c = sd[f"{n}.running_mean"].shape[0]
            ten[f"{n}.running_mean"] = torch.randn(c, generator=g) * 0.3
            ten[f"{n}.running_var"] = torch.rand(c, generator=g) * 2 + 0.3
    if "bn_params" in kinds:
        cfg["bn_params"] = True
        for n in bns:
            c = sd[f"{n}.weight"].shape[0]
            ten[f"{n}.weight"] = 1 + 0.3 * torch.randn(c, generator=g)
            ten[f"{n}.bias"] = 0.2 * torch.randn(c, generator=g)
    if "convs" in kinds or "all-convs" in kinds:
        convs = [n for n, mod in m.named_modules() if isinstance(mod, torch.nn.Conv2d)]
        cfg["convs"] = convs if "all-convs" in kinds else [convs[-1], convs[1]]
        for c in cfg["convs"]:
            for k in [k for k in sd if k.startswith(c + ".")]:
                ten[k] = sd[k] * (1 + 0.3 * torch.randn(sd[k].shape, generator=g))
    if "lora" in kinds:
        r = int(torch.randint(1, 5, (1,), generator=g))
        cfg["lora"] = {"r": r, "alpha": 2 * r, "module": "fc", "targets": ["1", "4"]}
        for t in ("1", "4"):
            lin = m.fc.get_submodule(t)
            ten[f"lora.model.{t}.lora_A.calibration.weight"] = 0.3 * torch.randn(r, lin.in_features, generator=g)
            ten[f"lora.model.{t}.lora_B.calibration.weight"] = 0.3 * torch.randn(lin.out_features, r, generator=g)
    if "head" in kinds:
        cfg["head"] = True
        ten["out.weight"] = sd["out.weight"] + 0.2 * torch.randn(sd["out.weight"].shape, generator=g)
        ten["out.bias"] = 0.2 * torch.randn(6, generator=g)
    if "affine" in kinds:
        cfg["affine"] = True
        ten["affine.weight"] = torch.eye(6) + 0.3 * torch.randn(6, 6, generator=g)
        ten["affine.bias"] = 0.3 * torch.randn(6, generator=g)
    return cfg, ten


def _vit_adapter(m, r: int, targets: tuple[str, ...], g: torch.Generator, head=False, affine=False):
    cfg = {"format": 1, "kind": "lora", "lora": {"r": r, "alpha": 3 * r, "targets": list(targets)}}
    enc = m.encoder.model if hasattr(m.encoder, "merge_and_unload") else m.encoder
    ten = {}
    for n, mod in enc.named_modules():
        if n.rpartition(".")[2] in targets:
            lin = mod if isinstance(mod, torch.nn.Linear) else mod.base_layer
            ten[f"lora.model.{n}.lora_A.calibration.weight"] = 0.3 * torch.randn(r, lin.in_features, generator=g)
            ten[f"lora.model.{n}.lora_B.calibration.weight"] = 0.3 * torch.randn(lin.out_features, r, generator=g)
    last = f"head.{len(m.head) - 1}"
    if head:
        cfg["head"] = True
        w = m.get_submodule(last).weight.detach()
        ten[f"{last}.weight"] = w + 0.2 * torch.randn(w.shape, generator=g)
        ten[f"{last}.bias"] = 0.2 * torch.randn(6, generator=g)
    if affine:
        cfg["affine"] = True
        ten["affine.weight"] = torch.eye(6) + 0.3 * torch.randn(6, 6, generator=g)
        ten["affine.bias"] = 0.3 * torch.randn(6, generator=g)
    return cfg, ten


def _clone(ten):
    return {k: v.clone() for k, v in ten.items()}


def _check_rows(bank, parent, arch, adapters: dict, rows, x, atol=ATOL):
    """Every row of the bank's outputs, features and head-on-features against adapt_model on a fresh copy of the
    parent, row alone; returns the largest difference and the smallest change an adapter made against the parent
    (outputs or features), so that a bank which ignored its adapters could not pass."""
    merged = {k: adapt_model(copy.deepcopy(parent), arch, cfg, _clone(ten)) for k, (cfg, ten) in adapters.items()}
    merged[None] = parent
    with torch.inference_mode():
        out, feat = bank(x, rows), bank.features(x, rows)
        head = bank.head_from_features(feat, rows)
    assert out.shape == (len(rows), 6) and feat.shape[0] == len(rows)
    worst, change = 0.0, float("inf")
    with torch.inference_mode():
        for i, a in enumerate(rows):
            xi = x[i : i + 1]
            ref, ref_f = merged[a](xi), merged[a].features(xi)
            torch.testing.assert_close(out[i : i + 1], ref, rtol=0, atol=atol)
            torch.testing.assert_close(feat[i : i + 1], ref_f, rtol=0, atol=atol)
            torch.testing.assert_close(head[i : i + 1], ref, rtol=0, atol=atol)
            worst = max(worst, float((out[i : i + 1] - ref).abs().max()), float((feat[i : i + 1] - ref_f).abs().max()))
            if a is not None:
                moved = max(float((ref - parent(xi)).abs().max()), float((ref_f - parent.features(xi)).abs().max()))
                change = min(change, moved)
    return worst, change


def _check_rows_bf16(bank, parent, arch, adapters: dict, rows, x) -> tuple[float, float]:
    """Under CPU bf16 autocast the merged model rounds W' = W + delta once, the bank rounds W and the delta apart:
    both are some 1e-3..1e-2 from fp32. The bank must be no further from the fp32 merged model than twice what the
    merged model itself loses to bf16, plus 2e-3. Returns (bank's error, merged model's error)."""
    merged = {k: adapt_model(copy.deepcopy(parent), arch, cfg, _clone(ten)) for k, (cfg, ten) in adapters.items()}
    merged[None] = parent
    bf16 = torch.autocast("cpu", dtype=torch.bfloat16)
    with torch.inference_mode():
        with bf16:
            out, feat = bank(x, rows), bank.features(x, rows)
        err_bank = err_merged = 0.0
        for i, a in enumerate(rows):
            xi = x[i : i + 1]
            ref, ref_f = merged[a](xi), merged[a].features(xi)
            with bf16:
                low, low_f = merged[a](xi).float(), merged[a].features(xi).float()
            err_bank = max(err_bank, float((out[i : i + 1].float() - ref).abs().max()))
            err_bank = max(err_bank, float((feat[i : i + 1].float() - ref_f).abs().max()))
            err_merged = max(err_merged, float((low - ref).abs().max()), float((low_f - ref_f).abs().max()))
    assert err_bank <= 2 * err_merged + 2e-3, (err_bank, err_merged)
    return err_bank, err_merged


CNN_KINDS = [
    {"bn_stats"},
    {"bn_params"},
    {"convs"},
    {"head"},
    {"affine"},
    {"bn_stats", "head"},
    {"bn_stats", "affine"},
    {"lora"},
    {"bn_stats", "bn_params", "convs", "lora", "head", "affine"},  # what gradient fine-tuning publishes
]


@pytest.mark.parametrize("kinds", CNN_KINDS, ids=["+".join(sorted(k)) for k in CNN_KINDS])
@pytest.mark.parametrize("autocast", [False, True], ids=["fp32", "bf16"])
def test_cnn_mixed_batch_equals_merged_models(kinds, autocast):
    parent = _cnn()
    before = {k: v.clone() for k, v in parent.state_dict().items()}
    g = torch.Generator().manual_seed(len(kinds))
    bank = AdapterBank(parent, "simple_cnn_lite")
    adapters = {f"tip{i}": _cnn_adapter(parent, kinds, g) for i in range(3)}
    adapters["other"] = _cnn_adapter(parent, {"bn_stats", "affine"} if "lora" in kinds else {"head"}, g)
    for k, (cfg, ten) in adapters.items():
        bank.add(k, cfg, _clone(ten))
    # mixed with the parent and another kind, and every row changed by the same kind (each layer's all-rows path)
    for rows in (["tip1", None, "tip0", "other", "tip1", "tip2", None], ["tip2", "tip0", "tip1"]):
        x = torch.rand(len(rows), 1, 32, 32, generator=g)
        if autocast:
            _check_rows_bf16(bank, parent, "simple_cnn_lite", adapters, rows, x)
        else:
            worst, change = _check_rows(bank, parent, "simple_cnn_lite", adapters, rows, x)
            assert change > 1e-3  # every adapter really changes its rows (far beyond the tolerance)
    for k, v in parent.state_dict().items():
        assert torch.equal(v, before[k]), k  # the parent is never changed


@pytest.mark.parametrize(
    "specs",
    [
        [(4, ("q_proj", "k_proj", "v_proj"))],
        [(2, ("q_proj", "v_proj")), (8, ("q_proj", "k_proj", "v_proj", "o_proj")), (1, ("fc1", "fc2"))],
    ],
    ids=["qkv-r4", "mixed-ranks-and-targets"],
)
@pytest.mark.parametrize("autocast", [False, True], ids=["fp32", "bf16"])
def test_tacvit_lora_mixed_batch_equals_merged_models(specs, autocast):
    parent = _vit()
    before = {k: v.clone() for k, v in parent.state_dict().items()}
    g = torch.Generator().manual_seed(1)
    adapters = {}
    for i, (r, targets) in enumerate(specs * 2):
        adapters[f"tip{i}"] = _vit_adapter(parent, r, targets, g, head=i % 2 == 1, affine=i % 3 != 0)
    adapters["head-only"] = _vit_adapter(parent, 1, ("nothing",), g, head=True, affine=True)
    adapters["head-only"][0].pop("lora")  # a TacViT adapter with no LoRA at all
    # a whole module's tensors replaced, its own (cls token, position embeddings) and its child's (the patch
    # projection): each runs once per group of rows with the same adapter, the child inside its parent's group
    cfg, ten = _vit_adapter(parent, 2, ("q_proj",), g)
    sd = parent.state_dict()
    emb = [k for k in sd if k.startswith("encoder.embeddings.")]
    ten.update({k: sd[k] + 0.3 * torch.randn(sd[k].shape, generator=g) for k in emb})
    adapters["embeddings"] = ({**cfg, "convs": ["encoder.embeddings"]}, ten)
    bank = AdapterBank(parent, "tacvit_test")
    for k, (cfg, ten) in adapters.items():
        bank.add(k, cfg, _clone(ten))
    for rows in ([*adapters, None, "tip0", "embeddings"], ["tip1", "tip0", "tip1"]):
        x = torch.rand(len(rows), 1, 32, 32, generator=g)
        if autocast:
            _check_rows_bf16(bank, parent, "tacvit_test", adapters, rows, x)
        else:
            worst, change = _check_rows(bank, parent, "tacvit_test", adapters, rows, x)
            assert change > 1e-2
    for k, v in parent.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_tacvit_parent_with_unmerged_peft_lora():
    """A parent still holding its own peft LoRA: adapt_model merges it first; the bank runs it as it is."""
    parent = _vit(lora_r=4)
    with torch.no_grad():
        for n, p in parent.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.3)
    g = torch.Generator().manual_seed(2)
    adapters = {
        "a": _vit_adapter(parent, 2, ("q_proj", "v_proj"), g, affine=True),
        "b": _vit_adapter(parent, 4, ("k_proj",), g, head=True),
    }
    bank = AdapterBank(parent, "tacvit_test")
    for k, (cfg, ten) in adapters.items():
        bank.add(k, cfg, _clone(ten))
    x = torch.rand(3, 1, 32, 32, generator=g)
    worst, change = _check_rows(bank, parent, "tacvit_test", adapters, ["b", None, "a"], x)
    assert change > 1e-3
    assert parent.has_lora  # not merged by the bank


def test_add_replace_remove_keys_nbytes():
    parent = _cnn()
    g = torch.Generator().manual_seed(3)
    bank = AdapterBank(parent, "simple_cnn_lite")
    x = torch.rand(2, 1, 32, 32, generator=g)
    with torch.inference_mode():
        plain = parent(x)
    cfg, ten = _cnn_adapter(parent, {"bn_stats", "affine"}, g)
    bank.add("a", cfg, _clone(ten))
    assert bank.keys() == ["a"]
    bn_channels = sum(parent.get_submodule(n).num_features for n in _bn_names(parent))
    # a scale and a shift per channel, and the output layer with the affine map folded in
    assert bank.nbytes("a") == 4 * (2 * bn_channels + parent.out.weight.numel() + parent.out.bias.numel())
    cfg2, ten2 = _cnn_adapter(parent, {"head"}, g)
    bank.add("a", cfg2, _clone(ten2))  # replaces
    assert bank.keys() == ["a"] and bank.nbytes("a") == 4 * (parent.out.weight.numel() + 6)
    ref = adapt_model(copy.deepcopy(parent), "simple_cnn_lite", cfg2, _clone(ten2))
    with torch.inference_mode():
        torch.testing.assert_close(bank(x, ["a", None]), torch.cat([ref(x[:1]), plain[1:]]), rtol=0, atol=ATOL)
        with pytest.raises(KeyError, match="no adapter 'b'"):
            bank(x, ["a", "b"])
        with pytest.raises(ValueError, match="2 frames"):
            bank(x, ["a"])
    bank.remove("a")
    assert bank.keys() == [] and not any(isinstance(m, _Slot) for m in bank.model.modules())
    with torch.inference_mode():
        assert torch.equal(bank(x, [None, None]), plain)
    with pytest.raises(KeyError):
        bank.remove("a")
    with pytest.raises(RuntimeError, match="eval mode"):
        bank.train()


def _bad_cases(parent_cnn, parent_vit):
    g = torch.Generator().manual_seed(4)
    cfg, ten = _cnn_adapter(parent_cnn, {"bn_stats", "affine"}, g)
    k = next(iter(ten))
    yield "cnn", {**cfg, "format": 2}, ten
    yield "cnn", cfg, {a: b for a, b in ten.items() if a != k}
    yield "cnn", cfg, {**ten, k: torch.zeros(3)}
    yield "cnn", cfg, {**ten, "stray": torch.zeros(1)}
    yield "cnn", cfg, {**ten, "affine.weight": torch.zeros(5, 5)}
    cfg, ten = _cnn_adapter(parent_cnn, {"bn_params", "convs", "head"}, g)
    yield "cnn", cfg, {**ten, "out.weight": torch.zeros(6, 3)}
    yield "cnn", cfg, {a: b for a, b in ten.items() if not a.startswith(cfg["convs"][0])}
    yield "cnn", cfg, {**ten, f"{_bn_names(parent_cnn)[0]}.weight": torch.zeros(2)}
    cfg, ten = _vit_adapter(parent_vit, 2, ("q_proj",), g)
    k = next(iter(ten))
    yield "vit", cfg, {**ten, k: torch.zeros(3, 32)}
    yield "vit", cfg, {a: b for a, b in ten.items() if a != k}
    yield "vit", cfg, {k.replace("layers.0", "layers.7"): v for k, v in ten.items()}
    yield "vit", cfg, {**ten, "lora.model.layers.0.attention.q_proj.lora_C.calibration.weight": torch.zeros(1)}
    yield "vit", cfg, {}


def test_errors_are_adapt_models():
    parent_cnn, parent_vit = _cnn(), _vit()
    banks = {"cnn": AdapterBank(parent_cnn, "simple_cnn_lite"), "vit": AdapterBank(parent_vit, "tacvit_test")}
    n = 0
    for which, cfg, ten in _bad_cases(parent_cnn, parent_vit):
        parent, arch = (parent_cnn, "simple_cnn_lite") if which == "cnn" else (parent_vit, "tacvit_test")
        with pytest.raises(CalibrationError) as expected:
            adapt_model(copy.deepcopy(parent), arch, cfg, _clone(ten))
        with pytest.raises(CalibrationError) as got:
            banks[which].add("x", cfg, _clone(ten))
        assert str(got.value) == str(expected.value)
        n += 1
    assert n == 13 and all(b.keys() == [] for b in banks.values())


@pytest.mark.parametrize("arch", ["simple_cnn_lite", "tacvit_test"])
def test_shared_layers_run_once_per_batch(arch):
    """Not one forward per adapter: in a batch of five adapters and the parent, every layer no adapter replaces
    runs once, on the whole batch (the per-row changes are gathered)."""
    parent = _cnn() if arch == "simple_cnn_lite" else _vit()
    g = torch.Generator().manual_seed(5)
    bank = AdapterBank(parent, arch)
    keys = [f"tip{i}" for i in range(5)]
    for k in keys:
        if arch == "simple_cnn_lite":
            bank.add(k, *_cnn_adapter(parent, {"bn_stats", "head", "lora"}, g))
        else:
            bank.add(
                k, *_vit_adapter(parent, 2 + int(k[-1]), ("q_proj", "k_proj", "v_proj"), g, head=True, affine=True)
            )
    calls: dict[str, list[int]] = {}
    hooks = [
        m.register_forward_hook(lambda mod, a, out, n=n: calls.setdefault(n, []).append(a[0].shape[0]))
        for n, m in bank._modules_by_name.items()  # the bank's own (unwrapped) layers, sharing the parent's tensors
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))
    ]
    try:
        with torch.inference_mode():
            bank(torch.rand(6, 1, 32, 32, generator=g), [*keys, None])
    finally:
        for h in hooks:
            h.remove()
    last = "out" if arch == "simple_cnn_lite" else f"head.{len(parent.head) - 1}"
    layers = {n for n, m in parent.named_modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))}
    assert set(calls) == layers
    for n, sizes in calls.items():
        assert sizes == ([1] if n == last else [6]), (n, sizes)  # the replaced output layer: the parent's row only


def test_a_channels_last_parent_keeps_its_layout_and_its_answers():
    """Over a channels_last parent (the service's serving copy) every convolution, batch norm and pooling of the
    bank sees NHWC activations, and the answers equal the merged models' (a batch norm turned into an addcmul once
    came back NCHW, and the pooling after it ran ~5x slower on the mixed layout)."""
    parent = _cnn().to(memory_format=torch.channels_last)
    g = torch.Generator().manual_seed(3)
    bank = AdapterBank(parent, "simple_cnn_lite")
    assert bank.channels_last and not AdapterBank(_cnn(), "simple_cnn_lite").channels_last
    full = {"bn_stats", "bn_params", "lora", "head", "affine"}
    # the last and the second convolution replaced, and every one (the first sees the one-channel frames)
    adapters = {f"tip{i}": _cnn_adapter(parent, full | {convs}, g) for i, convs in enumerate(("convs", "all-convs"))}
    for k, (cfg, ten) in adapters.items():
        bank.add(k, cfg, _clone(ten))
    layouts = []

    def record(module, args):
        x = args[0]
        if x.dim() == 4 and x.shape[1] > 1:  # the frames' one channel is contiguous in both layouts
            layouts.append((type(module).__name__, x.is_contiguous(memory_format=torch.channels_last)))

    hooks = [
        m.register_forward_pre_hook(record)
        for m in bank.model.modules()
        if isinstance(m, (torch.nn.Conv2d, torch.nn.MaxPool2d, torch.nn.ReLU, _Slot))
    ]
    rows = ["tip0", None, "tip1"]
    x = torch.rand(len(rows), 1, 32, 32, generator=g).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        bank(x, rows)
    for h in hooks:
        h.remove()
    assert {name for name, _ in layouts} >= {"Conv2d", "MaxPool2d", "_Slot"}
    assert all(nhwc for _, nhwc in layouts), layouts
    for name in adapters["tip1"][0]["convs"]:  # replaced weights in the parent's layout, the first one's too
        w = bank._state.entries["tip1"][name][1]["weight"]
        assert w.is_contiguous(memory_format=torch.channels_last) and (w.shape[1] > 1 or w.stride(1) == 1), name
    worst, change = _check_rows(bank, parent, "simple_cnn_lite", adapters, rows, x)
    assert change > 1e-3


@pytest.mark.parametrize(
    "kind", ["head", "affine", "bn_stats+head", "bn_stats", "bn_params+convs+lora+head", "bn_params+all-convs+lora"]
)
def test_the_random_adapters_that_timings_use_are_adapters_the_bank_serves(kind):
    """``random_cnn_adapter`` / ``random_lora_adapter`` stand in for fitted calibrations in ``timing`` and
    bench/adapters.py: each kind must load, change what the parent answers, and serve what its merged model does."""
    from tactile.adapter_bank import random_cnn_adapter, random_lora_adapter

    for parent, arch, make in (
        (_cnn(), "simple_cnn_lite", lambda p: random_cnn_adapter(p, kind, seed=1)),
        (_vit(), "tacvit_test", lambda p: random_lora_adapter(p, 2, seed=1)),
    ):
        cfg, ten = make(parent)
        bank = AdapterBank(parent, arch)
        bank.add("tip", cfg, _clone(ten))
        size = 32
        x = torch.rand(2, 1, size, size, generator=torch.Generator().manual_seed(0))
        worst, change = _check_rows(bank, parent, arch, {"tip": (cfg, ten)}, ["tip", None], x)
        assert worst < ATOL and change > 1e-3, (arch, kind, worst, change)
