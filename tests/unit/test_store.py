"""The model store: versions, aliases, sensors, integrity checks, hostile checkpoints and crash consistency."""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import random
import signal
import stat
import struct
import subprocess
import sys
import time
import tracemalloc
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save
from typer.testing import CliRunner

from model_store import (
    ConflictError,
    IntegrityError,
    InvalidReferenceError,
    ModelStore,
    NotFoundError,
    SensorRecord,
    StoreError,
    read_safetensors_header,
)
from model_store.cli import app
from model_store.store import CRASH_STEPS, ENV_CRASH_AT

REPO = Path(__file__).resolve().parents[2]
MANIFEST = {"checkpoint": {"arch": "x", "config": {}, "metrics": {"val_mae": {"z": 0.2, "Rx": 1.5}}}}


def weights(seed: int = 0, n: int = 12) -> bytes:
    rng = np.random.default_rng(seed)
    return st_save(
        {"head.weight": rng.standard_normal((n, 3)).astype(np.float32), "head.bias": np.zeros(3, np.float32)}
    )


@pytest.fixture()
def store(tmp_path) -> ModelStore:
    return ModelStore(tmp_path / "store")


def writable(path: Path) -> Path:
    path.chmod(path.stat().st_mode | stat.S_IWUSR)
    return path


def assert_consistent(s: ModelStore) -> None:
    """What every reader may rely on after any crash: everything verifies, aliases and sensors resolve."""
    bad = [r for r in s.verify_all() if not r.ok]
    assert not bad, bad
    for name in s.list_models():
        numbers = [v.version for v in s.versions(name)]
        assert numbers == sorted(numbers, key=int)
        for alias, version in s.aliases(name).items():
            assert version in numbers, (name, alias, version)
        for d in (s.root / "models" / name).iterdir():
            if d.name.isdigit():
                assert (d / "manifest.json").is_file() and (d / "model.safetensors").is_file(), d


# --------------------------------------------------------------------------------------------- basics


def test_publish_resolve_versions_and_aliases(store):
    w1, w2 = weights(1), weights(2)
    v1 = store.publish("cnn", w1, MANIFEST)
    assert (v1.version, v1.aliases, v1.parent) == ("1", ["latest"], None)
    assert v1.files == {"model.safetensors": hashlib.sha256(w1).hexdigest()}
    assert v1.manifest["checkpoint"] == MANIFEST["checkpoint"]
    assert v1.manifest["name"] == "cnn" and v1.manifest["version"] == "1" and v1.created.endswith("Z")
    v2 = store.publish("cnn", w2, MANIFEST, parent="1", aliases=("latest", "staging"))
    assert v2.version == "2" and v2.parent == "cnn:1"
    assert [v.version for v in store.versions("cnn")] == ["1", "2"]
    assert store.list_models() == ["cnn"]
    assert store.resolve("cnn").version == "2"  # no production: latest
    store.set_alias("cnn", "production", 1)
    assert store.resolve("cnn").version == "1"  # production wins
    assert store.resolve("cnn:latest").version == "2"
    assert store.resolve("cnn:staging").version == "2"
    assert store.resolve("cnn:1").aliases == ["production"]
    assert store.aliases("cnn") == {"latest": "2", "production": "1", "staging": "2"}
    store.remove_alias("cnn", "staging")
    assert "staging" not in store.aliases("cnn")
    assert store.manifest("cnn", "2")["parent"] == "cnn:1"
    # Published files are read-only and the weights come back byte for byte, verified.
    path = store.weights_path("cnn", "2")
    assert path.read_bytes() == w2 and not path.stat().st_mode & 0o222
    assert store.weights_bytes("cnn", 1) == w1
    for ref, exc in [
        ("cnn:nope", NotFoundError),
        ("cnn:7", NotFoundError),
        ("other", NotFoundError),
        ("cnn:", InvalidReferenceError),
        ("cnn:0", InvalidReferenceError),
    ]:
        with pytest.raises(exc):
            store.resolve(ref)
    with pytest.raises(NotFoundError):
        store.set_alias("cnn", "production", "9")
    with pytest.raises(InvalidReferenceError, match="number"):
        store.set_alias("cnn", "12", "1")
    with pytest.raises(StoreError, match="parent"):
        store.publish("cnn", w1, MANIFEST, parent="42")


def test_latest_without_alias_is_the_highest_version_and_root_from_env(tmp_path, monkeypatch):
    monkeypatch.setenv("TACTILE_STORE", str(tmp_path / "envstore"))
    s = ModelStore()
    assert s.root == tmp_path / "envstore"
    s.publish("m", weights(1), MANIFEST, aliases=())
    s.publish("m", weights(2), MANIFEST, aliases=())
    assert s.aliases("m") == {} and s.resolve("m").version == "2" and s.resolve("m:latest").version == "2"
    monkeypatch.delenv("TACTILE_STORE")
    # Without the variable: the per-user default that tactile-serve and tactile-train share.
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert ModelStore().root == tmp_path / "xdg" / "tactile" / "store"
    with pytest.raises(NotFoundError, match="not a model store"):
        ModelStore(tmp_path / "missing", create=False)


def test_alias_file_is_replaced_atomically(store):
    store.publish("m", weights(1), MANIFEST)
    store.publish("m", weights(2), MANIFEST, aliases=("latest", "production"))
    path = store.root / "models" / "m" / "aliases.json"
    original = open(path, "rb")  # kept open: an in-place rewrite would change what it reads
    old = original.read()

    def flip():  # a writer moving an alias back and forth as fast as it can
        s = ModelStore(store.root)
        for i in range(150):
            s.set_alias("m", "production", 1 + i % 2)

    pid = fork(flip)
    reads = 0
    while (done := os.waitpid(pid, os.WNOHANG)) == (0, 0):
        data = json.loads(path.read_bytes())  # never empty, never half-written
        assert data["latest"] == "2" and data["production"] in ("1", "2")
        reads += 1
    assert reads > 0 and os.waitstatus_to_exitcode(done[1]) == 0
    # Replaced by rename, never rewritten in place: the original file was unlinked with its contents intact.
    assert os.fstat(original.fileno()).st_nlink == 0
    original.seek(0)
    assert original.read() == old
    original.close()
    assert not [p for p in path.parent.iterdir() if p.name not in {"1", "2", "aliases.json", ".last_version"}]
    assert store.pending_tmp() == []


def test_generation_changes_on_every_kind_of_change(store):
    seen = [store.generation()]

    def changed():
        g = store.generation()
        assert g not in seen
        seen.append(g)

    assert store.generation() == seen[0]  # stable while nothing changes
    store.publish("m", weights(1), MANIFEST)
    changed()
    store.publish("m", weights(2), MANIFEST, aliases=())
    changed()
    store.set_alias("m", "production", "1")
    changed()
    store.set_alias("m", "production", "2")
    changed()
    store.remove_alias("m", "production")
    changed()
    store.put_sensor(SensorRecord(id="tip1", model="m:latest"))
    changed()
    store.put_sensor(SensorRecord(id="tip1", model="m:1", notes="moved"))
    changed()
    store.delete_sensor("tip1")
    changed()
    store.remove("m", "2")
    changed()
    assert store.generation() == seen[-1]


def test_remove_refuses_versions_in_use_and_never_reuses_numbers(store):
    store.publish("m", weights(1), MANIFEST, aliases=("latest", "production"))
    store.publish("m", weights(2), MANIFEST)
    store.publish("m", weights(3), MANIFEST, aliases=())
    store.put_sensor(SensorRecord(id="tip1", model="m:2"))
    with pytest.raises(ConflictError, match="alias production"):
        store.remove("m", "1")
    with pytest.raises(ConflictError, match="sensor tip1"):
        store.remove("m", "2")
    store.remove("m", "3")  # nothing points at it
    store.remove("m", "1", force=True)  # drops the production alias with it
    assert [v.version for v in store.versions("m")] == ["2"]
    assert store.aliases("m") == {"latest": "2"}
    assert store.publish("m", weights(4), MANIFEST).version == "4"  # 3 is gone but never reused
    with pytest.raises(NotFoundError):
        store.remove("m", "3")
    assert_consistent(store)


def test_sensor_records(store):
    store.publish("m", weights(1), MANIFEST)
    rec = store.put_sensor(
        SensorRecord(
            id="franka_tactip_1", model="m", notes="left finger", preprocess_overrides={"bbox": [10, 10, 200, 200]}
        )
    )
    assert store.get_sensor("franka_tactip_1") == rec
    assert [r.id for r in store.list_sensors()] == ["franka_tactip_1"]
    with pytest.raises(NotFoundError):
        store.put_sensor(SensorRecord(id="tip2", model="unknown:latest"))
    with pytest.raises(InvalidReferenceError, match=r"may set .*not \['contrast'\]"):
        store.put_sensor(SensorRecord(id="tip2", model="m", preprocess_overrides={"contrast": 2}))
    # size is the model's input: a sensor changing it made every prediction fail (the store used to accept it)
    with pytest.raises(InvalidReferenceError, match=r"not \['size'\]"):
        store.put_sensor(SensorRecord(id="tip2", model="m", preprocess_overrides={"size": 128}))
    with pytest.raises(InvalidReferenceError, match="invalid preprocess_overrides"):
        store.put_sensor(SensorRecord(id="tip2", model="m", preprocess_overrides={"bbox": [5, 5, 1, 1]}))
    with pytest.raises(NotFoundError):
        store.get_sensor("tip2")
    # A corrupt record is skipped by readers and reported by verify.
    (store.root / "sensors" / "broken.json").write_text("{not json")
    assert [r.id for r in store.list_sensors()] == ["franka_tactip_1"]
    bad = [r for r in store.verify_all() if not r.ok]
    assert [r.subject for r in bad] == ["sensor broken"]
    store.delete_sensor("franka_tactip_1")
    with pytest.raises(NotFoundError):
        store.delete_sensor("franka_tactip_1")


def test_validate_hook_sees_the_private_copy_and_can_refuse(store):
    seen = {}

    def refuse(path: Path, manifest: dict) -> None:
        seen["path"], seen["manifest"] = path, manifest
        assert path.read_bytes() == weights(1)
        raise ValueError("tensor head.weight has shape [12, 3], config expects [16, 3]")

    with pytest.raises(IntegrityError, match="refused by validation.*config expects"):
        store.publish("m", weights(1), MANIFEST, validate=refuse)
    assert seen["path"].parent.parent == store.root / ".tmp"
    assert seen["manifest"]["files"]["model.safetensors"] == hashlib.sha256(weights(1)).hexdigest()
    assert store.list_models() == [] and store.pending_tmp() == []
    assert store.publish("m", weights(1), MANIFEST, validate=lambda p, m: None).version == "1"


# --------------------------------------------------------------------------------------------- integrity


def test_tampered_weights_are_refused_naming_the_version_and_file(store):
    info = store.publish("m", weights(1), MANIFEST)
    path = writable(info.weights)
    data = bytearray(path.read_bytes())
    data[-3] ^= 0x01  # one bit in the tensor data: the header stays valid
    path.write_bytes(bytes(data))
    for call in (
        lambda: store.verify("m", "1"),
        lambda: store.weights_path("m", "1"),
        lambda: store.weights_bytes("m", "1"),
    ):
        with pytest.raises(IntegrityError, match=r"m:1: model\.safetensors fails its sha256 check"):
            call()
    assert store.weights_path("m", "1", verify=False) == path  # opting out is explicit
    assert [r.subject for r in store.verify_all() if not r.ok] == ["m:1"]


def test_truncated_weights_are_refused(store):
    info = store.publish("m", weights(1), MANIFEST)
    path = writable(info.weights)
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(IntegrityError, match=r"m:1: model\.safetensors fails its sha256.*truncated"):
        store.verify("m", "1")
    with pytest.raises(IntegrityError, match="truncated"):
        store.publish("m", path.read_bytes(), MANIFEST)


def test_edited_or_moved_manifest_and_stray_files_are_refused(store):
    info = store.publish("m", weights(1), MANIFEST)
    (info.path / "notes.txt").write_text("x")
    with pytest.raises(IntegrityError, match="not listed in the manifest: notes.txt"):
        store.verify("m", "1")
    (info.path / "notes.txt").unlink()
    mpath = writable(info.path / "manifest.json")
    manifest = json.loads(mpath.read_text())
    mpath.write_text(json.dumps({**manifest, "version": "7"}))
    with pytest.raises(IntegrityError, match="moved or edited"):
        store.verify("m", "1")


class Evil:
    """Unpickling this creates a marker file: proof of code execution if it ever happens."""

    marker: Path

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def hostile_payloads(marker: Path) -> dict[str, bytes]:
    import torch

    buf = io.BytesIO()
    torch.save({"w": torch.zeros(2), "evil": Evil(marker)}, buf)
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w") as z:  # the torch zip layout, built by hand as well
        z.writestr("archive/data.pkl", pickle.dumps(Evil(marker), protocol=2))
    return {
        "pickle-p2": pickle.dumps(Evil(marker), protocol=2),
        "pickle-p5": pickle.dumps({"state_dict": Evil(marker)}, protocol=5),
        "pickle-p0": pickle.dumps(Evil(marker), protocol=0),
        "torch.save": buf.getvalue(),
        "zip": zbuf.getvalue(),
    }


def test_pickles_and_torch_zips_are_refused_at_publish_and_verify_and_never_run(store, tmp_path):
    marker = tmp_path / "pwned"
    payloads = hostile_payloads(marker)
    assert not marker.exists()
    good = store.publish("m", weights(1), MANIFEST)
    for label, payload in payloads.items():
        expected = "pickle" if label.startswith("pickle") else "zip archive"
        with pytest.raises(IntegrityError, match=f"not a safetensors file.*{expected}"):
            store.publish("m", payload, MANIFEST)
        src = tmp_path / f"{label}.safetensors"
        src.write_bytes(payload)
        with pytest.raises(IntegrityError, match=expected):
            store.publish("m", src, MANIFEST)
        # Smuggled into a version with a matching hash (as a hand-edited store would be): refused at load.
        path = writable(good.weights)
        path.write_bytes(payload)
        mpath = writable(good.path / "manifest.json")
        manifest = json.loads(mpath.read_text())
        manifest["files"]["model.safetensors"] = hashlib.sha256(payload).hexdigest()
        mpath.write_text(json.dumps(manifest))
        with pytest.raises(IntegrityError, match=f"m:1/model.safetensors: not a safetensors file.*{expected}"):
            store.weights_path("m", "1")
    assert [v.version for v in store.versions("m")] == ["1"] and store.pending_tmp() == []
    assert not marker.exists(), "a pickle was executed"


def st_file(header: dict | bytes, data: bytes = b"", n: int | None = None) -> bytes:
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    return struct.pack("<Q", len(raw) if n is None else n) + raw + data


HOSTILE_HEADERS = {
    "empty": b"",
    "seven bytes": b"\x01" * 7,
    "huge header length": st_file(b"{}", n=2**62),
    "header longer than file": st_file(b'{"a":1}', n=4096),
    "not json": st_file(b"{garbage" + b" " * 8),
    "not utf-8": st_file(b"{\xff\xfe}"),
    "deeply nested": st_file(b"{" + b'"a":[' * 50_000 + b"]" * 50_000 + b"}"),
    "no tensors": st_file({"__metadata__": {"k": "v"}}),
    "unknown dtype": st_file({"w": {"dtype": "OBJ", "shape": [1], "data_offsets": [0, 8]}}, b"\0" * 8),
    "negative shape": st_file({"w": {"dtype": "F32", "shape": [-1], "data_offsets": [0, 4]}}, b"\0" * 4),
    "size disagrees with shape": st_file({"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 8]}}, b"\0" * 8),
    "offsets past the end": st_file({"w": {"dtype": "F32", "shape": [1024], "data_offsets": [0, 4096]}}, b"\0" * 8),
    "overlapping tensors": st_file(
        {
            "a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
            "b": {"dtype": "F32", "shape": [2], "data_offsets": [4, 12]},
        },
        b"\0" * 12,
    ),
    "gap between tensors": st_file(
        {
            "a": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]},
            "b": {"dtype": "F32", "shape": [1], "data_offsets": [8, 12]},
        },
        b"\0" * 12,
    ),
    "trailing bytes": st_file({"w": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}, b"\0" * 9),
    "metadata not strings": st_file(
        {"__metadata__": {"k": 1}, "w": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}, b"\0" * 4
    ),
}


@pytest.mark.parametrize("case", sorted(HOSTILE_HEADERS))
def test_malformed_safetensors_refused_without_allocating(store, case):
    payload = HOSTILE_HEADERS[case]
    tracemalloc.start()
    try:
        with pytest.raises(IntegrityError, match="publish of 'm'"):
            store.publish("m", payload, MANIFEST)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20, f"{case}: {peak} bytes allocated"
    assert store.list_models() == [] and store.pending_tmp() == []


def test_valid_files_that_look_like_pickles_are_accepted(store, tmp_path):
    # A header of 0x280 bytes makes the file start 0x80 0x02 - the pickle protocol-2 magic. Still valid safetensors.
    tensor = np.arange(6, dtype=np.float32)
    raw = json.dumps({"w": {"dtype": "F32", "shape": [6], "data_offsets": [0, 24]}}).encode()
    raw = raw.ljust(0x280, b" ")
    blob = st_file(raw, tensor.tobytes())
    assert blob[:2] == b"\x80\x02"
    np.testing.assert_array_equal(st_load(blob)["w"], tensor)  # the safetensors library agrees it is valid
    assert store.publish("m", blob, MANIFEST).version == "1"
    assert read_safetensors_header(store.weights_path("m", 1))["tensors"]["w"]["shape"] == [6]


def test_manifest_files_outside_the_version_folder_are_refused(store, tmp_path):
    digest = "0" * 64
    for bad in ("../../etc/passwd", "/etc/passwd", "..", "sub/model.safetensors", "manifest.json"):
        with pytest.raises(IntegrityError, match="not a plain file name"):
            store.publish("m", weights(1), {**MANIFEST, "files": {bad: digest}})
    with pytest.raises(IntegrityError, match="does not match the sha256"):
        store.publish("m", weights(1), {**MANIFEST, "files": {"model.safetensors": digest}})
    info = store.publish("m", weights(1), MANIFEST)
    mpath = writable(info.path / "manifest.json")
    manifest = json.loads(mpath.read_text())
    manifest["files"]["../../etc/passwd"] = digest
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(IntegrityError, match=r"m:1: manifest lists file '\.\./\.\./etc/passwd'"):
        store.verify("m", "1")
    # A weights file swapped for a link to identical bytes elsewhere is refused too.
    del manifest["files"]["../../etc/passwd"]
    mpath.write_text(json.dumps(manifest))
    outside = tmp_path / "outside.safetensors"
    outside.write_bytes(info.weights.read_bytes())
    info.weights.unlink()
    info.weights.symlink_to(outside)
    with pytest.raises(IntegrityError, match="symbolic link"):
        store.verify("m", "1")


TRAVERSAL = ["../evil", "a/b", "..", ".", "", "a..b", "/etc", "x" * 65, "a\x00b", "-a", "a b", "é", "a:b", "~root"]


@pytest.mark.parametrize("bad", TRAVERSAL)
def test_path_traversal_and_malformed_names_are_refused(store, tmp_path, bad):
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    store_refs = [f"m:{bad}"] + ([bad, f"{bad}:latest"] if ":" not in bad else [])
    calls = [
        lambda: store.publish(bad, weights(1), MANIFEST),
        lambda: store.publish("m", weights(1), MANIFEST, aliases=(bad,)),
        lambda: store.put_sensor(SensorRecord(id=bad, model="m")),
        lambda: store.get_sensor(bad),
        lambda: store.versions(bad),
        lambda: store.verify(bad, "1"),
        *[(lambda r=r: store.resolve(r)) for r in store_refs],
    ]
    for call in calls:
        with pytest.raises(InvalidReferenceError):
            call()
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


# --------------------------------------------------------------------------------------------- crashes


def fork(fn) -> int:
    """Run ``fn`` in a forked child (cheap: model_store is already imported); exit 0 on success, 1 on error."""
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            fn()
            code = 0
        finally:
            os._exit(code)
    return pid


def exit_code(pid: int) -> int:
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])


def classify_leftovers(s: ModelStore) -> list[str]:
    """Where a kill landed, judged from what it left in .tmp/."""
    kinds = []
    for name in s.pending_tmp():
        p = s.root / ".tmp" / name
        if name.endswith(".rm"):
            kinds.append("remove")
        elif p.is_dir():
            kinds.append("publish:manifest-written" if (p / "manifest.json").exists() else "publish:copying-weights")
        else:
            kinds.append("atomic-write:" + name.rsplit("--", 1)[-1].split(".", 1)[-1])  # <tag>.<target name>
    return kinds


def _crash_child(root: Path, step: str, payload: bytes) -> int:
    code = (
        "import sys; from model_store import ModelStore\n"
        "ModelStore(sys.argv[1]).publish('m', open(sys.argv[2], 'rb').read(), "
        "{'checkpoint': {'arch': 'x', 'config': {}}}, aliases=('latest', 'production'))\n"
    )
    src = root.parent / "crash_weights.safetensors"
    src.write_bytes(payload)
    env = {**os.environ, ENV_CRASH_AT: step, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-c", code, str(root), str(src)], env=env, timeout=60).returncode


def test_publish_crashing_at_each_step_leaves_the_store_consistent(store):
    store.publish("m", weights(0), MANIFEST, aliases=("latest", "production"))
    for step in CRASH_STEPS:
        before = [v.version for v in store.versions("m")]
        gen = store.generation()
        assert _crash_child(store.root, step, weights(len(before))) == 86, step
        assert_consistent(store)
        after = [v.version for v in store.versions("m")]
        aliases = store.aliases("m")
        if CRASH_STEPS.index(step) < CRASH_STEPS.index("renamed"):
            assert after == before and store.resolve("m").version == before[-1], step  # old version serves
        else:
            assert len(after) == len(before) + 1, step  # the version is whole; only aliases may lag
            assert aliases["production"] == (after[-1] if step == "aliased" else before[-1]), step
            assert store.generation() != gen, step  # visible to pollers even though the bump never ran
        # The crashed publish's leftovers (owner dead) are swept by `verify --fix`, and by the next publish.
        leftovers = store.pending_tmp()
        assert bool(leftovers) == (step in ("copied", "validated", "locked", "manifest")), (step, leftovers)
        report = cli("verify", "--fix", "--store", str(store.root))
        assert report["ok"] and report["cleaned_tmp"] == leftovers and report["pending_tmp"] == [], step
    assert_consistent(store)


def _publish_loop(root: Path, blob: bytes, seed: int) -> None:
    s = ModelStore(root)
    rng = random.Random(seed)
    for i in range(10_000):
        s.publish("m", blob, MANIFEST, aliases=("latest",) + (("production",) if i % 3 == 0 else ()))
        if i % 2:
            s.put_sensor(SensorRecord(id=f"tip{i % 3}", model=rng.choice(["m", "m:latest", "m:production"])))
        vs = [v.version for v in s.versions("m")]
        if len(vs) > 4:
            aliases, sensors = s.users_of("m", vs[0])
            if not sensors:
                s.remove("m", vs[0], force=True)


def test_kill_9_during_publish_at_random_moments(store, capsys):
    """SIGKILL a process that publishes, re-aliases, registers sensors and removes versions in a loop, at random
    moments; after each kill the store verifies and a reader running concurrently never saw half a version."""
    rng = random.Random(1234)
    tensor = np.random.default_rng(0).standard_normal(1_000_000).astype(np.float32)
    blob = st_save({"w": tensor})  # 4 MB: copying, hashing and fsyncing take long enough to be hit
    store.publish("m", blob, MANIFEST, aliases=("latest", "production"))
    trials, reader_checks, reader_gone = 30, 0, 0
    landed: Counter[str] = Counter()
    for trial in range(trials):
        pid = fork(lambda: _publish_loop(store.root, blob, trial))
        deadline = time.monotonic() + rng.uniform(0.02, 0.6)
        while time.monotonic() < deadline:  # a reader in the parent, racing the writer
            try:
                info = store.resolve("m")
                store.verify(info.name, info.version)
                reader_checks += 1
            except NotFoundError:
                reader_gone += 1  # removed between resolve and verify: allowed, not half-seen
        os.kill(pid, signal.SIGKILL)
        assert exit_code(pid) == -signal.SIGKILL, "the writer stopped by itself: it failed before the kill"
        landed.update(classify_leftovers(store) or ["between writes"])
        assert_consistent(store)
        store.clean_tmp()
        assert store.pending_tmp() == []
    assert store.publish("m", blob, MANIFEST).version  # the store still takes writes
    assert_consistent(store)
    with capsys.disabled():
        print(
            f"\n[kill -9] trials={trials} inconsistencies=0 landed={dict(sorted(landed.items()))} "
            f"reader verifies={reader_checks} reader saw-removed={reader_gone} "
            f"versions published={store.versions('m')[-1].version}"
        )


def test_concurrent_publishes_get_distinct_versions(store, tmp_path):
    per_child, children = 5, []
    for c in range(2):
        out = tmp_path / f"child{c}.txt"

        def publish_some(c=c, out=out):
            s = ModelStore(store.root)
            got = [s.publish("m", weights(c * 100 + i), MANIFEST).version for i in range(per_child)]
            out.write_text(" ".join(got))

        children.append((fork(publish_some), out))
    got = []
    for pid, out in children:
        assert exit_code(pid) == 0
        got += out.read_text().split()
    assert sorted(got, key=int) == [str(i) for i in range(1, 2 * per_child + 1)]
    for v in store.versions("m"):
        assert v.manifest["version"] == v.version
    assert_consistent(store)


# --------------------------------------------------------------------------------------------- CLI


def cli(*args: str, code: int = 0) -> dict | list:
    result = CliRunner().invoke(app, [*args, "--json"])
    assert result.exit_code == code, result.output
    assert not isinstance(result.exception, Exception) or isinstance(result.exception, SystemExit), result.exception
    return json.loads(result.stdout)


def test_cli_json_commands(tmp_path):
    root = str(tmp_path / "store")
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes(weights(1))
    (ckpt / "manifest.json").write_text(json.dumps(MANIFEST))
    s = "--store"
    # This manifest names no real architecture: validation refuses it, --no-validate lets it through.
    assert "refused by validation" in cli("publish", "cnn", str(ckpt), s, root, code=1)["error"]
    nv = "--no-validate"
    assert cli("publish", "cnn", str(ckpt), "--alias", "production", nv, s, root)["version"] == "1"
    assert cli("publish", "cnn", str(ckpt), "--parent", "1", nv, s, root)["parent"] == "cnn:1"
    listed = cli("list", s, root)
    assert [v["version"] for v in listed[0]["versions"]] == ["1", "2"]
    assert listed[0]["versions"][0]["metrics"] == MANIFEST["checkpoint"]["metrics"]
    shown = cli("show", "cnn", s, root)
    assert shown["version"] == "1" and shown["manifest"]["checkpoint"]["arch"] == "x"
    assert cli("alias", "cnn", "production", "2", s, root)["aliases"]["production"] == "2"
    assert cli("verify", s, root)["ok"] is True
    assert cli("sensors", s, root) == []
    # A tampered version: verify exits 1 and names it; errors are JSON + exit 1, never a traceback.
    w = writable(tmp_path / "store/models/cnn/1/model.safetensors")
    w.write_bytes(w.read_bytes()[:-1] + b"\x07")
    report = cli("verify", s, root, code=1)
    assert report["ok"] is False
    assert [r["subject"] for r in report["results"] if not r["ok"]] == ["cnn:1"]
    assert "cnn:1: model.safetensors fails its sha256" in report["results"][0]["error"]
    assert cli("verify", "cnn:2", s, root)["ok"] is True
    assert "alias production" in cli("rm", "cnn", "2", s, root, code=1)["error"]
    assert cli("rm", "cnn", "1", s, root)["removed"] == "cnn:1"
    assert "invalid model name" in cli("show", "../etc", s, root, code=1)["error"]
    assert "not a model store" in cli("list", s, str(tmp_path / "nowhere"), code=1)["error"]
    human = CliRunner().invoke(app, ["list", "--store", root])
    assert human.exit_code == 0 and "cnn" in human.stdout


def test_cli_publish_validates_a_real_checkpoint(tmp_path):
    """A tiny simple_cnn saved by the core checkpoint code: accepted whole, refused with one tensor mis-shaped."""
    import torch

    from tactile.checkpoint import CheckpointMeta, save_checkpoint
    from tactile.models import create_model
    from tactile.preprocess import PreprocessParams
    from tactile.targets import TargetSpec

    torch.manual_seed(0)
    model = create_model("simple_cnn", num_targets=2, image_size=32, filters=4, fc_units=8)
    meta = CheckpointMeta(
        arch="simple_cnn",
        config=model.config,
        preprocess=PreprocessParams(size=32),
        targets=TargetSpec(names=("z", "Rx"), ranges={"z": (0.0, 4.0), "Rx": (-10.0, 10.0)}),
    )
    good = save_checkpoint(model, meta, tmp_path / "good")
    root = str(tmp_path / "store")
    info = cli("publish", "cnn", str(good), "--store", root)
    assert info["version"] == "1" and info["manifest"]["checkpoint"]["arch"] == "simple_cnn"
    # Same manifest, weights from a wider model: every header is valid, the shapes are not.
    wider = create_model("simple_cnn", num_targets=2, image_size=32, filters=4, fc_units=16)
    bad = save_checkpoint(wider, meta, tmp_path / "bad")
    (bad / "manifest.json").write_text((good / "manifest.json").read_text())
    err = cli("publish", "cnn", str(bad), "--store", root, code=1)["error"]
    assert "refused by validation" in err and "shape" in err
    assert [v["version"] for v in cli("list", "--store", root)[0]["versions"]] == ["1"]
