"""The model store under a full disk, at scale and in its error messages; seeding that keeps operator data.

Fault injection: every call of the store that can allocate space (``os.write``, ``os.fsync``, ``os.open`` with
``O_CREAT``, ``os.mkdir``, ``os.link``, ``os.rename``, ``os.replace``) goes through ``model_store.store.os``; the
tests swap that module for one that raises ENOSPC at the k-th such call, for every k until the operation succeeds,
and check that each failure left the store exactly as it was and that the retry succeeds.
"""

from __future__ import annotations

import copy
import errno
import fcntl
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save as st_save

import model_store.calibrations as calibrations_mod
import model_store.store as store_mod
from model_store import (
    ConflictError,
    IntegrityError,
    InvalidReferenceError,
    ModelStore,
    NotFoundError,
    SensorRecord,
    StoreError,
    StoreFullError,
)
from model_store.calibrations import CalibrationJobs

MANIFEST = {"checkpoint": {"arch": "x", "config": {}, "reference": {"components": [[0.5] * 8] * 8}}}


def weights(seed: int = 0) -> bytes:
    return st_save({"w": np.random.default_rng(seed).standard_normal(64).astype(np.float32)})


@pytest.fixture
def store(tmp_path) -> ModelStore:
    s = ModelStore(tmp_path / "store")
    s.publish("m", weights(0), MANIFEST, aliases=("latest", "production"))
    s.publish("m", weights(1), MANIFEST, aliases=("latest",))
    s.set_alias("m", "staging", "1")
    s.put_sensor(
        SensorRecord(id="tip_a", model="m:production", notes="left", preprocess_overrides={"thresh": [11, -5]})
    )
    s.put_sensor(SensorRecord(id="tip_b", model="m:latest"))
    return s


# ------------------------------------------------------------------------------------------------ fault injection


class FullDisk:
    """Stands in for the ``os`` module of the store: the k-th call that may allocate space raises ENOSPC (k=0:
    every such call does, i.e. the disk stays full)."""

    COUNTED = ("write", "fsync", "mkdir", "link", "rename", "replace")

    def __init__(self, real, k: int):
        self._real, self.k, self.calls, self.hit = real, k, 0, False

    def __getattr__(self, name):
        attr = getattr(self._real, name)
        if name in self.COUNTED:

            def faulty(*args, **kwargs):
                self._count()
                return attr(*args, **kwargs)

            return faulty
        return attr

    def open(self, path, flags, *args, **kwargs):
        if flags & self._real.O_CREAT:
            self._count()
        return self._real.open(path, flags, *args, **kwargs)

    def _count(self) -> None:
        self.calls += 1
        if self.k == 0 or self.calls == self.k:
            self.hit = True
            raise OSError(errno.ENOSPC, "No space left on device")


def state(s: ModelStore) -> dict:
    """Everything a reader or a later writer could see: every file's bytes (the lock file aside), folders, the
    generation token and the verification of everything."""
    files = {}
    for p in sorted(s.root.rglob("*")):
        rel = str(p.relative_to(s.root))
        if rel == ".lock":
            continue
        files[rel] = "<dir>" if p.is_dir() else p.read_bytes()
    return {"files": files, "generation": s.generation(), "verify": [(r.subject, r.ok) for r in s.verify_all()]}


def _copy_store(template: ModelStore, dest: Path) -> ModelStore:
    shutil.copytree(template.root, dest, symlinks=True)
    return ModelStore(dest)


OPS = {
    "put_sensor (new)": lambda s: s.put_sensor(SensorRecord(id="tip_new", model="m:production", notes="new")),
    "put_sensor (replace)": lambda s: s.put_sensor(SensorRecord(id="tip_a", model="m:1", notes="moved")),
    "delete_sensor": lambda s: s.delete_sensor("tip_b"),
    "set_alias": lambda s: s.set_alias("m", "production", "2"),
    "set_alias (new alias)": lambda s: s.set_alias("m", "canary", "2"),
    "remove_alias": lambda s: s.remove_alias("m", "staging"),
    "publish": lambda s: s.publish("m", weights(7), MANIFEST, aliases=("latest", "production")),
    "publish (new model)": lambda s: s.publish("n", weights(8), MANIFEST, aliases=("latest",)),
    "remove --force": lambda s: s.remove("m", "1", force=True),
    # A calibration's adapter and its sensor's new binding, in one change.
    "publish + bind sensor": lambda s: s.publish(
        "cal-tip_a",
        weights(9),
        MANIFEST,
        parent="m:1",
        aliases=("latest",),
        bind=lambda ref: SensorRecord(
            **{**s.get_sensor("tip_a").model_dump(), "model": ref, "previous_model": "m:production"}
        ),
    ),
}


@pytest.mark.parametrize("op", list(OPS))
def test_every_mutation_is_all_or_nothing_when_the_disk_fills_at_any_write(store, tmp_path, monkeypatch, op):
    real_os = store_mod.os
    k, failures = 1, 0
    while True:
        s = _copy_store(store, tmp_path / f"k{k}")
        before = state(s)
        fault = FullDisk(real_os, k)
        monkeypatch.setattr(store_mod, "os", fault)
        try:
            OPS[op](s)
        except StoreFullError as exc:
            monkeypatch.setattr(store_mod, "os", real_os)
            failures += 1
            msg = str(exc)
            assert "disk is full" in msg and "nothing was changed" in msg, msg
            assert str(s.root) not in msg and str(tmp_path) not in msg, msg
            assert exc.errno == errno.ENOSPC and isinstance(exc, OSError)
            assert state(s) == before, f"{op}: ENOSPC at write call {k} changed the store"
            OPS[op](s)  # the retry, disk free again: succeeds (no 409, nothing half-made in the way)
            assert state(s)["files"] != before["files"]
        else:
            monkeypatch.setattr(store_mod, "os", real_os)
            # Succeeded: the fault fell after the change was made (an fsync of a folder) or beyond the last call.
            assert state(s)["files"] != before["files"]
            # (every version and alias verifies; a forced removal may leave a sensor's reference dangling)
            assert all(ok for subject, ok in state(s)["verify"] if not subject.startswith("sensor "))
            if not fault.hit:
                break
        finally:
            monkeypatch.setattr(store_mod, "os", real_os)
        k += 1
    assert failures >= 3, f"{op}: only {failures} write points were hit"


def test_publish_with_bind_makes_the_version_and_the_binding_together(store):
    info = store.publish(
        "cal-tip_a",
        weights(9),
        MANIFEST,
        parent="m:1",
        bind=lambda ref: SensorRecord(id="tip_a", model=ref, notes="left", previous_model="m:production"),
    )
    rec = store.get_sensor("tip_a")
    assert info.ref == "cal-tip_a:1" and rec.model == "cal-tip_a:1" and rec.previous_model == "m:production"
    before = state(store)
    with pytest.raises(InvalidReferenceError):  # a binding the store refuses: no version either
        store.publish(
            "cal-tip_a",
            weights(10),
            MANIFEST,
            bind=lambda ref: SensorRecord(id="tip_a", model=ref, preprocess_overrides={"size": 128}),
        )
    assert state(store)["files"] == before["files"] and store.versions("cal-tip_a")[-1].version == "1"


def test_put_sensor_on_a_full_disk_then_retry_is_created_not_conflict(store, monkeypatch):
    """The reported bug: the record was written, the generation bump failed, the client got an error, the sensor was
    registered anyway and the retry got 409."""
    before = state(store)
    monkeypatch.setattr(store_mod, "os", FullDisk(store_mod.os, 0))
    with pytest.raises(StoreFullError):
        store.put_sensor(SensorRecord(id="tip_c", model="m"), replace=False)
    monkeypatch.undo()
    assert state(store) == before
    with pytest.raises(NotFoundError):
        store.get_sensor("tip_c")
    assert store.put_sensor(SensorRecord(id="tip_c", model="m"), replace=False).id == "tip_c"
    with pytest.raises(ConflictError):
        store.put_sensor(SensorRecord(id="tip_c", model="m"), replace=False)


def test_calibration_job_files_are_all_or_nothing_on_a_full_disk(tmp_path, monkeypatch):
    jobs = CalibrationJobs(tmp_path / "store")
    job = jobs.create("tip_a", b"x,y\n1,2\n", {"f1.png": b"\x89PNG" + b"0" * 100, "f2.png": b"\x89PNG" + b"1" * 100})
    before_job = jobs.get(job["id"])
    real_os = calibrations_mod.os
    k = 1
    while True:
        fault = FullDisk(real_os, k)
        monkeypatch.setattr(calibrations_mod, "os", fault)
        monkeypatch.setattr(store_mod, "os", fault)
        listing = sorted(str(p) for p in (tmp_path / "store" / "calibrations").rglob("*") if p.name != ".lock")
        try:
            jobs.update(job["id"], progress=0.5, stage="fitting")
        except StoreFullError as exc:
            assert "nothing was changed" in str(exc)
            monkeypatch.undo()
            assert jobs.get(job["id"]) == before_job
            assert (
                sorted(str(p) for p in (tmp_path / "store" / "calibrations").rglob("*") if p.name != ".lock") == listing
            )
        else:
            monkeypatch.undo()
            assert jobs.get(job["id"])["progress"] == 0.5
            if not fault.hit:
                break
            jobs._write(jobs.path(job["id"]) / "job.json", before_job)
        k += 1
    for k in range(1, 12):
        fault = FullDisk(real_os, k)
        monkeypatch.setattr(calibrations_mod, "os", fault)
        monkeypatch.setattr(store_mod, "os", fault)
        try:
            jobs.create("tip_b", b"x,y\n", {"f.png": b"\x89PNG" + b"2" * 50})
        except StoreFullError:
            monkeypatch.undo()
            assert [j["id"] for j in jobs.list()] == [job["id"]]
            assert list((tmp_path / "store" / ".tmp").iterdir()) == []
        else:
            monkeypatch.undo()
            break


def _can_mount_tmpfs(where: Path) -> str | None:
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(where)], capture_output=True, text=True)
    return None if r.returncode == 0 else (r.stderr.strip() or f"mount exited {r.returncode}")


def test_a_really_full_tmpfs_store_changes_nothing_and_retries_succeed(tmp_path):
    """The same on a real, small filesystem filled to the last byte (needs permission to mount a tmpfs)."""
    mnt = tmp_path / "small"
    why = _can_mount_tmpfs(mnt)
    if why is not None:
        pytest.skip(f"cannot mount a tmpfs here: {why}")
    try:
        s = ModelStore(mnt / "store")
        s.publish("m", weights(0), MANIFEST, aliases=("latest", "production"))
        s.put_sensor(SensorRecord(id="tip_a", model="m"))
        filler = mnt / "filler"
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
        for size in (65536, 4096, 512, 1):  # to the last byte
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
        os.close(fd)
        before = state(s)
        attempts = [
            lambda: s.put_sensor(SensorRecord(id="tip_new", model="m", notes="x" * 3000)),
            lambda: s.set_alias("m", "staging", "1"),
            lambda: s.publish("m", weights(1), MANIFEST),
        ]
        for attempt in attempts:
            with pytest.raises(StoreFullError) as info:
                attempt()
            assert str(mnt) not in str(info.value)
            assert state(s) == before
        filler.unlink()
        for attempt in attempts:
            attempt()
        assert s.get_sensor("tip_new").notes == "x" * 3000 and s.aliases("m")["staging"] == "1"
        assert [v.version for v in s.versions("m")] == ["1", "2"]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


# ------------------------------------------------------------------------------------------------ messages


def test_a_model_with_every_version_removed_says_it_has_no_versions_left(store):
    for rec in store.list_sensors():
        store.delete_sensor(rec.id)
    store.remove("m", "1", force=True)
    store.remove("m", "2", force=True)
    for call in (
        lambda: store.resolve("m"),
        lambda: store.resolve("m:latest"),
        lambda: store.versions("m"),
        lambda: store.resolve_key("m"),
    ):
        with pytest.raises(NotFoundError) as info:
            call()
        assert "has no versions left" in str(info.value) and "None" not in str(info.value)
    assert store.list_models() == []
    with pytest.raises(NotFoundError, match="no model named"):
        store.resolve("never")


def test_store_error_messages_never_carry_the_absolute_store_path(store, tmp_path):
    root = str(store.root)
    messages = []

    def message_of(call, kind=StoreError):
        with pytest.raises(kind) as info:
            call()
        messages.append(str(info.value))

    message_of(lambda: store.resolve("m:9"), NotFoundError)
    message_of(lambda: store.verify("m", 9), NotFoundError)
    message_of(lambda: store.resolve("m:nope"), NotFoundError)
    message_of(lambda: store.set_alias("m", "production", "9"), NotFoundError)
    message_of(lambda: store.publish("m", tmp_path / "missing" / "model.safetensors", MANIFEST), NotFoundError)
    # A tampered file, a version folder replaced by a symbolic link, a manifest replaced by one.
    w = store.root / "models" / "m" / "2" / "model.safetensors"
    os.chmod(w, 0o644)
    w.write_bytes(w.read_bytes()[:-4] + b"\0\0\0\0")
    message_of(lambda: store.verify("m", 2), IntegrityError)
    vdir = store.root / "models" / "m" / "1"
    real = tmp_path / "elsewhere"
    shutil.copytree(vdir, real)
    shutil.rmtree(vdir)
    os.symlink(real, vdir)
    message_of(lambda: store.verify("m", 1))
    os.unlink(vdir)
    shutil.copytree(real, vdir)
    mpath = vdir / "manifest.json"
    os.chmod(vdir, 0o755)
    shutil.move(mpath, real / "manifest2.json")
    os.symlink(real / "manifest2.json", mpath)
    message_of(lambda: store.verify("m", 1), IntegrityError)
    # The writers' lock held by someone else for longer than the timeout.
    fd = os.open(store.root / ".lock", os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        message_of(lambda: ModelStore(store.root, lock_timeout=0.05).set_alias("m", "staging", "2"), ConflictError)
    finally:
        os.close(fd)
    assert len(messages) == 9
    for msg in messages:
        assert root not in msg and str(tmp_path) not in msg, msg


# ------------------------------------------------------------------------------------------------ reading at scale


def test_list_sensors_parses_only_records_that_changed(store, monkeypatch):
    for i in range(50):
        store.put_sensor(SensorRecord(id=f"s{i:03d}", model="m"))
    parsed = []
    original = SensorRecord.model_validate.__func__

    def counting(cls, data, *a, **kw):
        parsed.append(data.get("id") if isinstance(data, dict) else data)
        return original(cls, data, *a, **kw)

    monkeypatch.setattr(SensorRecord, "model_validate", classmethod(counting))
    reader = ModelStore(store.root)  # another process's view: its own caches
    assert len(reader.list_sensors()) == 52 and len(parsed) == 52
    parsed.clear()
    assert len(reader.list_sensors()) == 52 and parsed == []  # nothing changed: nothing parsed
    store.put_sensor(SensorRecord(id="s007", model="m", notes="a"))
    store.put_sensor(SensorRecord(id="s007", model="m", notes="b"))  # same size, right after
    store.delete_sensor("s010")
    recs = {r.id: r for r in reader.list_sensors()}
    assert parsed == ["s007"] and "s010" not in recs and recs["s007"].notes == "b"
    # The caller's records are its own: changing one does not change what the next caller gets.
    recs["s007"].notes = "scribbled"
    recs["s007"].preprocess_overrides["thresh"] = [1, 1]
    again = reader.get_sensor("s007")
    assert again.notes == "b" and again.preprocess_overrides == {}


def test_resolve_reads_a_manifest_once_until_it_or_the_aliases_change(store, monkeypatch):
    reads = []
    original = store_mod._read_json

    def counting(path, *a, **kw):
        reads.append(Path(path).name)
        return original(path, *a, **kw)

    monkeypatch.setattr(store_mod, "_read_json", counting)
    reader = ModelStore(store.root)
    for _ in range(200):
        assert reader.resolve("m").version == "1"
        assert reader.resolve("m:latest").version == "2"
    assert reads.count("manifest.json") == 2 and reads.count("aliases.json") == 1
    store.set_alias("m", "production", "2")  # another writer moves the alias
    assert reader.resolve("m").version == "2" and reader.resolve("m").aliases == ["latest", "production"]
    store.remove("m", "1", force=True)
    with pytest.raises(NotFoundError):
        reader.resolve("m:1")
    assert reader.verify("m", 2).version == "2"  # verification reads the files themselves


def test_shared_manifests_refuse_changes_and_copies_are_plain(store):
    info = store.resolve("m")
    with pytest.raises(TypeError, match="read-only"):
        info.manifest["checkpoint"]["arch"] = "y"
    with pytest.raises(TypeError, match="read-only"):
        info.manifest["checkpoint"]["reference"]["components"].append([0.0])
    with pytest.raises(TypeError, match="read-only"):
        info.manifest.pop("checkpoint")
    mine = store.manifest("m", 1)
    mine["checkpoint"]["arch"] = "y"
    deep = copy.deepcopy(info.manifest)
    deep["checkpoint"]["reference"]["components"].append([0.0])
    assert store.resolve("m").manifest["checkpoint"]["arch"] == "x"
    assert len(store.resolve("m").manifest["checkpoint"]["reference"]["components"]) == 8
    assert json.loads(json.dumps(info.manifest)) == json.loads((info.path / "manifest.json").read_text())
    assert info.model_dump(mode="json")["manifest"]["checkpoint"]["arch"] == "x"


def test_sensor_pages_and_count(store):
    for i in range(10):
        store.put_sensor(SensorRecord(id=f"s{i}", model="m"))
    ids = store.sensor_ids()
    assert ids == sorted(ids) and store.sensor_count() == 12 == len(ids)
    assert [r.id for r in store.list_sensors(offset=2, limit=3)] == ids[2:5]
    assert [r.id for r in store.list_sensors(offset=11)] == ids[11:]
    assert store.list_sensors(offset=50, limit=5) == []
    (store.root / "sensors" / "not a name.json").write_text("{}")
    assert store.sensor_count() == 12


# ------------------------------------------------------------------------------------------------ seeding


def test_seeding_creates_only_missing_sensors(tmp_path, default_dir):
    from service.seed import seed_store_if_empty

    s = ModelStore(tmp_path / "store")
    assert seed_store_if_empty(s, default_dir)
    s.put_sensor(
        SensorRecord(
            id="sim_tip_0", model="default", notes="operator: left finger", preprocess_overrides={"thresh": [13, -4]}
        )
    )
    s.delete_sensor("sim_tip_2")
    s.remove("default", "1", force=True)
    assert s.list_models() == []
    assert seed_store_if_empty(s, default_dir)
    kept = s.get_sensor("sim_tip_0")
    assert kept.notes == "operator: left finger" and kept.preprocess_overrides == {"thresh": [13, -4]}
    assert s.get_sensor("sim_tip_2").notes == "test"  # missing: created again
    assert s.resolve("default").version == "2"


# ------------------------------------------------------------------------------------------------ through the app


@pytest.mark.usefixtures("no_tactile_env")
def test_restart_after_every_model_was_removed_keeps_the_operators_sensor_records(tmp_path, default_dir):
    from support import make_settings, running

    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        assert c.get("/v1/sensors/sim_tip_0").json()["status"] == "ready"
    s = ModelStore(settings.store)
    s.put_sensor(
        SensorRecord(
            id="sim_tip_0",
            model="default:production",
            notes="operator: left finger, re-glued",
            preprocess_overrides={"thresh": [13, -4]},
        )
    )
    s.remove("default", "1", force=True)  # every model gone: the next start seeds the store again
    assert s.list_models() == []
    with running(settings) as c:
        assert c.get("/v1/models").json()[0]["versions"] == ["2"]
        body = c.get("/v1/sensors/sim_tip_0").json()
        assert body["status"] == "ready" and body["version"] == "2"
    kept = ModelStore(settings.store).get_sensor("sim_tip_0")
    assert kept.notes == "operator: left finger, re-glued"
    assert kept.preprocess_overrides == {"thresh": [13, -4]} and kept.model == "default:production"


@pytest.mark.usefixtures("no_tactile_env")
def test_register_on_a_full_disk_is_507_store_full_and_the_retry_is_201(tmp_path, default_dir, monkeypatch):
    from support import AUTH, make_settings, running

    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        store = ModelStore(settings.store)
        before = state(store)
        body = {"id": "franka_tip", "model": "default:production", "notes": "right finger"}
        monkeypatch.setattr(store_mod, "os", FullDisk(store_mod.os, 0))
        r = c.post("/v1/sensors", json=body, headers=AUTH)
        monkeypatch.undo()
        assert r.status_code == 507, r.text
        err = r.json()
        assert err["code"] == "store_full" and err["status"] == 507 and "disk is full" in err["error"]
        assert "nothing was changed" in err["error"] and str(settings.store) not in err["error"]
        assert state(store) == before
        assert c.get("/v1/sensors/franka_tip").status_code == 404
        r = c.post("/v1/sensors", json=body, headers=AUTH)
        assert r.status_code == 201, r.text


@pytest.mark.usefixtures("no_tactile_env")
def test_a_model_with_no_versions_left_is_a_404_saying_so(tmp_path, default_dir):
    from support import make_settings, running

    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        ModelStore(settings.store).remove("default", "1", force=True)
        for path in ("/v1/models/default", "/v1/models/default?version=1"):
            r = c.get(path)
            assert r.status_code == 404, r.text
            assert "has no versions left" in r.json()["error"] and "None" not in r.json()["error"], r.text
