"""tactile-experiments: the smoke profile end to end, and the planning, tables and report logic on their own."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from training.experiments.cli import app
from training.experiments.profiles import (
    ALL_PROTOCOLS,
    CPU,
    PAPER,
    REAL_CROSS,
    REAL_OWN,
    SMOKE,
    TR1_TE1,
    TR4_TEU,
    TR5_TE1,
)
from training.experiments.protocols import filter_units, plan_units
from training.experiments.report import write_report
from training.experiments.runner import StudyError, StudyOptions, run_study
from training.experiments.splits import sensor_split
from training.experiments.tables import build_tables, table_markdown

REPO = Path(__file__).resolve().parents[2]
REAL = Path(os.environ.get("TACTILE_REAL_DATA", REPO.parent / "shared" / "data" / "tactip_real"))
HAS_REAL = all((REAL / s / "targets_images.csv").is_file() for s in SMOKE.real.sensors)
SIM = [f"sim_tip_{i}" for i in range(5)]
SIX = ["z", "Rx", "Ry", "Fx", "Fy", "Fz"]


def _finite(v) -> bool:
    return v is not None and math.isfinite(v)


# -- the smoke profile, run once for the module --------------------------------------------------------


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    # One torch thread: on a shared 2-core machine it is several times faster than two.
    result = run_study(SMOKE, StudyOptions(out=out, real_root=REAL if HAS_REAL else out / "no-real", threads=1))
    return out, result


def test_smoke_tables_have_the_papers_shape(smoke):
    out, result = smoke
    tables = json.loads((out / "tables.json").read_text())
    want = [TR4_TEU, TR5_TE1, TR1_TE1] + ([REAL_OWN, REAL_CROSS] if HAS_REAL else [])
    assert sorted(tables) == sorted(want)
    for proto in (TR1_TE1, TR5_TE1, TR4_TEU):
        t = tables[proto]
        assert t["complete"] and not t["missing_runs"]
        assert t["sensors"] == SIM and len(t["rows"]) == 5
        assert t["targets"] == SIX
        fams = ["cnn", "tacvit", "tacvit_pt"] if proto == TR4_TEU else ["cnn", "tacvit"]
        assert t["families"] == fams
        for row in t["rows"]:
            for f in fams:
                assert all(_finite(row["mae"][f][tg]) and row["mae"][f][tg] >= 0 for tg in SIX), (proto, row)
        for f in fams:
            assert all(_finite(t["mean"][f][tg]) and _finite(t["std"][f][tg]) for tg in SIX)
            assert all(t["n"][f][tg] == 5 for tg in SIX)
        assert set(t["ratio_to_cnn"]) == set(fams) - {"cnn"}
        assert all(_finite(r) and r > 0 for rs in t["ratio_to_cnn"].values() for r in rs.values())
        # The mean is the mean of the rows (not something else).
        assert t["mean"]["cnn"]["z"] == pytest.approx(np.mean([r["mae"]["cnn"]["z"] for r in t["rows"]]))


@pytest.mark.skipif(not HAS_REAL, reason=f"real TacTip data not found at {REAL} (set TACTILE_REAL_DATA)")
def test_smoke_real_tables_cover_both_sensors_pose_only(smoke):
    out, _ = smoke
    tables = json.loads((out / "tables.json").read_text())
    for proto in (REAL_OWN, REAL_CROSS):
        t = tables[proto]
        assert t["complete"]
        assert sorted(t["sensors"]) == sorted(SMOKE.real.sensors)
        assert t["targets"] == ["z", "Rx", "Ry"]  # no forces on the real sets
        for row in t["rows"]:
            assert all(_finite(row["mae"][f][tg]) for f in t["families"] for tg in t["targets"])
    assert tables[REAL_CROSS]["families"] == ["cnn", "tacvit", "tacvit_pt"]


def test_smoke_writes_every_output(smoke):
    out, result = smoke
    for name in ("tables.md", "tables.csv", "tables.json", "report.md", "study.json"):
        assert (out / name).is_file(), name
    tables = json.loads((out / "tables.json").read_text())
    figs = {p.name for p in (out / "figures").glob("*.png")}
    for proto in tables:
        slug = proto.replace(" ", "_")
        assert f"strip_{slug}.png" in figs and f"scatter_{slug}.png" in figs
        assert (out / f"table_{slug}.md").is_file()
    # One finished run folder per planned unit, each with finite metrics and per-frame errors.
    study = json.loads((out / "study.json").read_text())
    assert sorted(study["runs_finished"]) == sorted(study["runs_planned"])
    for run_id in study["runs_planned"]:
        m = json.loads((out / "runs" / run_id / "metrics.json").read_text())
        assert m["id"] == run_id
        assert all(_finite(v) for e in m["evaluations"] for v in e["mae"].values())
        z = np.load(out / "runs" / run_id / "errors.npz")
        for e in m["evaluations"]:
            err = z[f"{e['test_sensor']}__abs_error"]
            assert err.shape == (e["frames"], len(m["targets"]))
            # metrics.json's MAE is the mean of the stored per-frame errors.
            assert np.nanmean(err[:, 0]) == pytest.approx(e["mae"][m["targets"][0]], rel=1e-5)
    # The CSV is long-format: protocol, sensor, family, target, unit, mae — one line per cell.
    with (out / "tables.csv").open() as f:
        rows = list(csv.DictReader(f))
    t4 = [r for r in rows if r["protocol"] == TR4_TEU and r["test_sensor"].startswith("sim_tip")]
    assert len(t4) == 5 * 3 * 6
    report = (out / "report.md").read_text()
    assert "paper TacViT" in report and "0.0800" in report and "Tactile self-supervised pretraining" in report
    assert "strip_Tr4-TeU.png" in report


def test_rerun_skips_finished_runs_and_force_redoes_them(smoke):
    out, _ = smoke
    opts = StudyOptions(out=out, real_root=REAL if HAS_REAL else out / "no-real", threads=1)
    figs = out / "figures"

    def drawn():
        return {p.name: p.stat().st_mtime_ns for p in figs.glob("*.png")}

    first = drawn()
    (figs / "strip_Tr5-Te1.png").unlink()  # a figure that went missing is drawn again
    run_study(SMOKE, opts)
    study = json.loads((out / "study.json").read_text())
    assert study["run_info"]["runs_done_now"] == 0
    assert study["run_info"]["runs_skipped"] == len(study["runs_planned"])
    # Nothing changed, so no other figure was drawn again; the missing one's protocol was.
    again = drawn()
    assert again.keys() == first.keys()
    assert {n for n in first if again[n] != first[n]} == {"strip_Tr5-Te1.png", "scatter_Tr5-Te1.png"}
    run_dir = out / "runs" / "sim" / TR1_TE1 / "cnn" / "sensor=sim_tip_0"
    before = (run_dir / "metrics.json").stat().st_ino, (run_dir / "metrics.json").stat().st_mtime_ns
    run_study(SMOKE, replace_opts(opts, force=True, only=f"sim/{TR1_TE1}/cnn/sensor=sim_tip_0"))
    info = json.loads((out / "study.json").read_text())["run_info"]
    assert info["runs_done_now"] == 1
    after = (run_dir / "metrics.json").stat().st_ino, (run_dir / "metrics.json").stat().st_mtime_ns
    assert after != before  # rewritten, by replacing the whole run folder: no temp folders left behind
    assert not list(run_dir.parent.glob(".*tmp*"))
    # The rerun's protocol has new figures; the others are as they were.
    last = drawn()
    assert {n for n in last if last[n] != again[n]} == {f"strip_{TR1_TE1}.png", f"scatter_{TR1_TE1}.png"}


def test_train_seed_changes_the_training_and_keeps_the_data_and_splits(smoke, tmp_path):
    import shutil

    out, _ = smoke
    other = tmp_path / "seed7"
    shutil.copytree(out / "data", other / "data")  # the same hand: the profile seed made it
    unit = f"sim/{TR1_TE1}/cnn/sensor=sim_tip_0"
    run_study(SMOKE, StudyOptions(out=other, real_root=out / "no-real", threads=1, only=unit, train_seed=7))
    a = json.loads((out / "runs" / unit / "metrics.json").read_text())
    b = json.loads((other / "runs" / unit / "metrics.json").read_text())
    assert a["train"]["seed"] == SMOKE.seed and b["train"]["seed"] == 7 and b["seed"] == SMOKE.seed
    assert (a["train_frames"], a["val_frames"]) == (b["train_frames"], b["val_frames"])
    assert a["evaluations"][0]["frames"] == b["evaluations"][0]["frames"]
    assert a["train"]["history"][0]["train_loss"] != b["train"]["history"][0]["train_loss"]


def test_report_rerenders_from_the_runs_and_keeps_the_last_runs_setup_facts(smoke, tmp_path):
    out, _ = smoke
    copy = tmp_path / "study"
    shutil.copytree(out, copy)
    run_info = json.loads((copy / "study.json").read_text())["run_info"]
    (copy / "report.md").unlink()
    r = CliRunner().invoke(
        app,
        [
            "report",
            "--profile",
            "smoke",
            "--out",
            str(copy),
            "--real-data",
            str(REAL if HAS_REAL else copy / "no-real"),
        ],
    )
    assert r.exit_code == 0, r.output
    report = (copy / "report.md").read_text()
    # The wall time and device of the run that trained, not the zeros of the invocation that only re-rendered.
    assert f"wall time of the last `tactile-experiments run` {run_info['wall_s'] / 60:.1f} min" in report
    assert f"device `{run_info['device']}`" in report and "re-rendered by `tactile-experiments report`" in report
    assert "paper TacViT" in report and "strip_Tr4-TeU.png" in report
    # Without a study.json the report says it does not know, rather than writing 0.0 min.
    (copy / "study.json").unlink()
    r = CliRunner().invoke(
        app,
        [
            "report",
            "--profile",
            "smoke",
            "--out",
            str(copy),
            "--real-data",
            str(REAL if HAS_REAL else copy / "no-real"),
        ],
    )
    assert r.exit_code == 0, r.output
    report = (copy / "report.md").read_text()
    assert "left no record of its device or wall time" in report and "wall time of" not in report


def test_a_failing_run_is_reported_and_keeps_the_previous_result(smoke, monkeypatch):
    import training.experiments.runner as runner

    out, _ = smoke
    run_id = f"sim/{TR4_TEU}/cnn/heldout=sim_tip_1"
    metrics = out / "runs" / run_id / "metrics.json"
    before = metrics.read_bytes()

    def broken(**kw):
        raise RuntimeError("simulated training failure")

    monkeypatch.setattr(runner, "train_family", broken)
    opts = StudyOptions(
        out=out,
        real_root=REAL if HAS_REAL else out / "no-real",
        threads=1,
        force=True,
        only=f"{run_id},sim/{TR4_TEU}/cnn/heldout=sim_tip_2",
    )
    run_study(SMOKE, opts)  # does not raise: the other selected run is still attempted
    info = json.loads((out / "study.json").read_text())["run_info"]
    assert [f["id"] for f in info["failed"]] == [run_id, f"sim/{TR4_TEU}/cnn/heldout=sim_tip_2"]
    assert "simulated training failure" in info["failed"][0]["error"]
    assert metrics.read_bytes() == before  # the finished run from before is untouched
    assert "failed in this invocation" in (out / "report.md").read_text()


def replace_opts(opts: StudyOptions, **kw) -> StudyOptions:
    from dataclasses import replace as dc_replace

    return dc_replace(opts, **kw)


def test_publish_best_puts_each_family_in_the_store(smoke, tmp_path):
    from model_store.store import ModelStore

    out, _ = smoke
    store = tmp_path / "store"
    run_study(
        SMOKE,
        StudyOptions(
            out=out, real_root=REAL if HAS_REAL else out / "no-real", threads=1, publish_best="smoke", store=store
        ),
    )
    s = ModelStore(store)
    names = s.list_models()
    assert "smoke-cnn" in names and "smoke-tacvit" in names
    info = s.resolve("smoke-tacvit:latest")
    exp = info.checkpoint["metrics"]["experiment"]
    assert exp["run_id"] == f"sim/{TR5_TE1}/tacvit/all"
    assert len(exp["evaluations"]) == 5


# -- planning, splits, tables, report (no training) ----------------------------------------------------


def test_plan_counts_and_order():
    units = plan_units(SMOKE, SIM, ["franka_tactip_1", "cr_tactip"])
    ids = [u.id for u in units]
    assert len(ids) == len(set(ids)) == 13 + 13 + 7
    # The questions asked (unseen fingertip, unseen sensor) run first, so a study cut short still answers them.
    assert all("Tr4-TeU" in i for i in ids[:15])
    assert all(i.startswith("real/") for i in ids[15:21])
    tr4 = [u for u in units if u.id.startswith("sim/Tr4-TeU/cnn/")]
    for u in tr4:
        held = u.evaluations[0].test_sensor
        assert held not in u.train_sensors and len(u.train_sensors) == 4
    real = [u for u in units if u.id == "real/Tr1/cnn/train=cr_tactip"][0]
    assert [(e.protocol, e.test_sensor) for e in real.evaluations] == [
        (REAL_OWN, "cr_tactip"),
        (REAL_CROSS, "franka_tactip_1"),
    ]
    assert plan_units(SMOKE, SIM, []) and all(u.domain == "sim" for u in plan_units(SMOKE, SIM, []))
    assert [u.id for u in filter_units(units, "sim/Tr4-TeU/tacvit_pt/*")] == [
        f"sim/Tr4-TeU/tacvit_pt/heldout={s}" for s in SIM
    ]


def test_splits_are_disjoint_deterministic_and_per_sensor():
    a = sensor_split(100, "sim_tip_0", 0, 0.25, 0.1)
    b = sensor_split(100, "sim_tip_0", 0, 0.25, 0.1)
    c = sensor_split(100, "sim_tip_1", 0, 0.25, 0.1)
    assert len(a.test) == 25 and len(a.val) + len(a.train) == 75
    assert not set(a.test) & set(a.train) and not set(a.test) & set(a.val) and not set(a.val) & set(a.train)
    assert sorted(np.concatenate([a.train, a.val, a.test])) == list(range(100))
    assert np.array_equal(a.test, b.test) and not np.array_equal(a.test, c.test)
    with pytest.raises(ValueError):
        sensor_split(2, "x", 0, 0.25, 0.1)


def _fake_metrics(units, mae_of):
    out = []
    for u in units:
        evs = [
            {
                "protocol": e.protocol,
                "test_sensor": e.test_sensor,
                "frames": 10,
                "mae": {t: mae_of(u.family, t) for t in (SIX if u.domain == "sim" else SIX[:3])},
            }
            for e in u.evaluations
        ]
        out.append({"id": u.id, "evaluations": evs})
    return out


def test_missing_runs_are_marked_not_hidden():
    units = plan_units(SMOKE, SIM, [])
    metrics = [m for m in _fake_metrics(units, lambda f, t: 1.0) if m["id"] != "sim/Tr4-TeU/tacvit/heldout=sim_tip_3"]
    t = build_tables(SMOKE, units, metrics)[TR4_TEU]
    assert not t["complete"] and t["missing_runs"] == ["sim/Tr4-TeU/tacvit/heldout=sim_tip_3"]
    assert t["n"]["tacvit"]["z"] == 4 and t["n"]["cnn"]["z"] == 5
    md = table_markdown(t)
    assert "Incomplete: 1 run(s) not finished" in md and "—" in md


def test_report_states_where_we_are_worse_from_the_numbers(tmp_path):
    units = plan_units(SMOKE, SIM, [])
    # TacViT twice the CNN's error on every target: the report must say it loses on all six.
    metrics = _fake_metrics(units, lambda f, t: {"cnn": 0.5, "tacvit": 1.0, "tacvit_pt": 0.25}[f])
    tables = build_tables(SMOKE, units, metrics)
    assert tables[TR4_TEU]["ratio_to_cnn"]["tacvit"]["Fz"] == pytest.approx(2.0)
    write_report(SMOKE, tables, tmp_path, {"device": "cpu", "cpu_count": 2, "wall_s": 1.0}, None)
    text = (tmp_path / "report.md").read_text()
    assert "our TacViT beats our CNN on 0 of 6 targets; it is worse on z, Rx, Ry, Fx, Fy, Fz." in text
    assert "our TacViT (tactile-pretrained) beats our CNN on 6 of 6 targets" in text
    # 1.0 mm against the paper's 0.080 mm is 12.5x worse; 1.0 deg is better than its 2.71 and 1.83 deg.
    assert (
        "Our TacViT is worse than the paper's TacViT on 4 of 6 targets (our MAE / paper MAE: z 12.5×, Fx 5.6×" in text
    )


def test_report_before_sets_an_earlier_studys_means_beside_this_ones(tmp_path):
    from training.experiments.tables import write_tables

    units = plan_units(SMOKE, SIM, [])
    before, now = tmp_path / "before", tmp_path / "now"
    # Before: TacViT twice the CNN's error; now: half of it.
    old = build_tables(
        SMOKE, units, _fake_metrics(units, lambda f, t: {"cnn": 0.5, "tacvit": 1.0, "tacvit_pt": 1.0}[f])
    )
    before.mkdir()
    write_tables(old, before)
    new = build_tables(
        SMOKE, units, _fake_metrics(units, lambda f, t: {"cnn": 0.5, "tacvit": 0.25, "tacvit_pt": 1.0}[f])
    )
    now.mkdir()
    write_report(SMOKE, new, now, {"device": "cpu", "cpu_count": 2, "wall_s": 1.0}, None, before)
    text = (now / "report.md").read_text()
    assert f"## Before and after: against `{before}`" in text
    section = text.split("## Before and after")[1].split("\n## ")[0]
    tr4 = section.split("Tr4-TeU:")[1]
    assert "| paper TacViT | 0.0800 | 2.71 | 1.83 | 0.180 | 0.160 | 0.430 |" in tr4
    assert "| before: TacViT / CNN | 2.00 | 2.00 |" in tr4 and "| now: TacViT / CNN | 0.500 | 0.500 |" in tr4
    with pytest.raises(ValueError, match="tables.json"):
        write_report(SMOKE, new, now, {"device": "cpu"}, None, tmp_path / "nowhere")


def test_report_before_leaves_out_protocols_this_study_did_not_run(tmp_path):
    """A study run with --only 'sim/Tr4-TeU/*' (a second training seed) has no other protocol: no empty tables."""
    from training.experiments.tables import write_tables

    units = plan_units(SMOKE, SIM, [])
    before, now = tmp_path / "before", tmp_path / "now"
    before.mkdir()
    write_tables(build_tables(SMOKE, units, _fake_metrics(units, lambda f, t: 0.5)), before)
    only_tr4 = [m for m in _fake_metrics(units, lambda f, t: 0.25) if m["id"].startswith("sim/Tr4-TeU/")]
    now.mkdir()
    write_report(SMOKE, build_tables(SMOKE, units, only_tr4), now, {"device": "cpu"}, None, before)
    section = (now / "report.md").read_text().split("## Before and after")[1].split("\n## ")[0]
    assert "Tr4-TeU:" in section and "| now: CNN | 0.250 |" in section
    assert "Tr1-Te1:" not in section and "Tr5-Te1:" not in section
    assert "## Real sensors" not in (now / "report.md").read_text()


def test_profiles_are_consistent():
    for p in (SMOKE, CPU, PAPER):
        assert p.baseline.arch == "simple_cnn"
        keys = [f.key for f in p.families]
        assert len(keys) == len(set(keys))
        if any(f.init == "tactile" for f in p.families):
            assert p.pretrain is not None
        if any(f.init == "simsup" for f in p.families):
            assert p.sim_pretrain is not None
    # The cpu study runs the ablation's winner on every protocol.
    winner = CPU.family("tacvit_convflat_sim")
    assert winner.config["patch_size"] == 8 and CPU.size % 8 == 0
    assert winner.init == "simsup" and winner.protocols == ALL_PROTOCOLS
    assert (winner.config["stem"], winner.config["pooling"]) == ("conv", "flatten")
    assert PAPER.family("tacvit").arch == "tacvit_b16_224" and PAPER.family("tacvit").init == "imagenet"


def test_each_sim_pretrained_family_starts_from_its_own_architectures_pretraining(tmp_path):
    """Two families that start from a supervised sim pretraining, a CNN and a TacViT: each gets its own, in its
    own architecture (the first keeps the folder every earlier study used), and each run starts from its own."""
    from dataclasses import replace

    from tactile.checkpoint import read_manifest
    from training.experiments.profiles import Family, Pretrain

    cnn, tacvit = SMOKE.family("cnn"), SMOKE.family("tacvit")
    profile = replace(
        SMOKE,
        families=(
            cnn,
            replace(cnn, key="cnn_sim", label="CNN (sim-pretrained)", init="simsup", role="vit", protocols=(TR4_TEU,)),
            # (lora_r 0, as the cpu profile's TacViT: a sim pretraining is saved merged, so it fits no adapters)
            Family(
                "tacvit_sim", "TacViT", tacvit.arch, {**tacvit.config, "lora_r": 0}, tacvit.train, "simsup", (TR4_TEU,)
            ),
        ),
        sim_pretrain=Pretrain(sim_fingertips=2, frames_per_fingertip=4, epochs=1, batch_size=8),
    )
    out = tmp_path / "study"
    only = f"sim/{TR4_TEU}/cnn_sim/heldout=sim_tip_0,sim/{TR4_TEU}/tacvit_sim/heldout=sim_tip_0"
    run_study(profile, StudyOptions(out=out, real_root=out / "no-real", threads=1, only=only))
    first, second = out / "pretrained" / "sim_supervised", out / "pretrained" / "sim_supervised-tacvit_sim"
    assert read_manifest(first).arch == cnn.arch and read_manifest(second).arch == tacvit.arch
    for fam, start in (("cnn_sim", first), ("tacvit_sim", second)):
        run = out / "runs" / "sim" / TR4_TEU / fam / "heldout=sim_tip_0"
        assert read_manifest(run / "checkpoint").training["init_checkpoint"] == str(start.resolve()), fam


def test_paper_profile_needs_a_local_snapshot(tmp_path):
    with pytest.raises(StudyError, match="--pretrained"):
        run_study(PAPER, StudyOptions(out=tmp_path / "paper"))
    assert not (tmp_path / "paper" / "data").exists()  # refused before generating anything


def test_cli_errors_are_clear(tmp_path):
    r = CliRunner().invoke(app, ["run", "--profile", "nope", "--out", str(tmp_path)])
    assert r.exit_code != 0 and "unknown profile" in r.output
    r = CliRunner().invoke(
        app, ["run", "--profile", "paper", "--out", str(tmp_path), "--pretrained", str(tmp_path / "x")]
    )
    assert r.exit_code != 0 and "not a folder" in r.output
    r = CliRunner().invoke(app, ["list", "--profile", "cpu"])
    assert r.exit_code == 0 and "Tr4-TeU" in r.output


def test_publish_best_with_a_bad_name_or_store_fails_before_any_run(tmp_path):
    pytest.importorskip("model_store")
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    for extra, says in (
        (["--publish-best", "bad/name", "--store", str(tmp_path / "store")], "invalid model name"),
        (["--publish-best", "x" * 70, "--store", str(tmp_path / "store")], "invalid model name"),
        (["--publish-best", "smoke", "--store", str(not_a_dir / "store")], "cannot create model store"),
        (["--publish-best", "smoke"], "needs --store"),
    ):
        out = tmp_path / "study"
        r = CliRunner().invoke(app, ["run", "--profile", "smoke", "--out", str(out), *extra], env={"TACTILE_STORE": ""})
        assert r.exit_code == 2 and says in r.output, r.output
        assert not any(out.iterdir())  # no hand generated, nothing trained


def test_a_reused_encoder_must_match_the_real_split(tmp_path):
    from dataclasses import replace as dc_replace

    import cv2

    from training.experiments.profiles import RealData
    from training.experiments.runner import _check_encoder_matches

    real = tmp_path / "real_a"
    (real / "processed_images").mkdir(parents=True)
    rows = ["sensor_image,pose_z,pose_Rx,pose_Ry"]
    for i in range(40):
        cv2.imwrite(str(real / "processed_images" / f"image_{i}.png"), np.zeros((16, 16), np.uint8))
        rows.append(f"image_{i}.png,1,0,0")
    (real / "targets_images.csv").write_text("\n".join(rows) + "\n")
    prof = dc_replace(SMOKE, real=RealData(sensors=("real_a",), limit=40))
    enc = tmp_path / "enc"
    enc.mkdir()
    split = sensor_split(40, "real_a", prof.seed, prof.splits.test_fraction, prof.splits.val_fraction)
    meta = {
        "real": {"real_a": {"frames": len(split.trainval)}},
        "real_split": {
            "seed": prof.seed,
            "test_fraction": prof.splits.test_fraction,
            "val_fraction": prof.splits.val_fraction,
        },
    }
    (enc / "tactile_pretrain.json").write_text(json.dumps(meta))
    _check_encoder_matches(prof, enc, [real])  # consistent: accepted
    # The same encoder for a study that keeps only 30 frames: another split, whose test frames it may have seen.
    with pytest.raises(StudyError, match="could include test frames"):
        _check_encoder_matches(dc_replace(prof, real=RealData(sensors=("real_a",), limit=30)), enc, [real])
    meta["real_split"]["seed"] = 99
    (enc / "tactile_pretrain.json").write_text(json.dumps(meta))
    with pytest.raises(StudyError, match="real split"):
        _check_encoder_matches(prof, enc, [real])


def test_newsensor_protocol_goes_from_zero_shot_to_calibrated_and_draws_the_curve(tmp_path):
    import json

    from typer.testing import CliRunner

    from tactile.checkpoint import save_checkpoint
    from tactile.dataset import merged_target_spec
    from tactile.sim.generate import generate
    from training.experiments.cli import app
    from training.trainer import TrainConfig, fit, load_folders, make_parts

    generate(tmp_path / "hand", n_sensors=2, per_sensor=40, seed=0, overwrite=True, progress=False)
    fs = load_folders([tmp_path / "hand" / "sim_tip_0"], size=32)
    tr, va = make_parts(fs, 0.2, 0)
    r = fit(
        TrainConfig(
            arch="simple_cnn_lite",
            model={"image_size": 32},
            epochs=2,
            batch_size=16,
            progress=False,
            reference_frames=16,
        ),
        tr,
        va,
        merged_target_spec(fs),
        fs[0].preprocess.with_overrides(size=32),
    )
    parent = save_checkpoint(r.model, r.meta, tmp_path / "parent")
    out = tmp_path / "curve"
    res = CliRunner().invoke(
        app,
        [
            "newsensor",
            "--parent",
            str(parent),
            "--name",
            "tiny-cnn",
            "--data",
            str(tmp_path / "hand" / "sim_tip_1"),
            "--frames",
            "0",
            "12",
            "--seeds",
            "0",
            "--test",
            "10",
            "--option",
            "gd_epochs=3",
            "--save-predictions",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    rows = json.loads((out / "calibration_curve.json").read_text())
    assert [r["frames"] for r in rows] == [0, 12] and rows[0]["method"] == "parent"
    for r in rows:  # each row's predictions, scored again, give its figures
        saved = np.load(out / "predictions" / f"tiny-cnn_s0_n{r['frames']}.npz")
        assert saved["pred"].shape == saved["target"].shape == (10, len(saved["names"])) and len(saved["test"]) == 10
        z = list(saved["names"]).index("z")
        assert np.mean(np.abs(saved["pred"][:, z] - saved["target"][:, z])) == pytest.approx(r["z"], abs=1e-4)
    assert rows[1]["options"] == {"gd_epochs": 3}
    assert all(r["test_frames"] == 10 and r["z"] >= 0 for r in rows)
    table = (out / "calibration_curve.md").read_text()
    assert (out / "calibration_curve.png").stat().st_size > 0 and "| frames |" in table
    assert "| simple_cnn_lite (tiny-cnn, rotation estimated) | 12 | 1 |" in table
    # Shifted test views: the zero-shot row is the parent's mean over 5 views, and the curve says so.
    args = ["newsensor", "--parent", str(parent), "--name", "tiny-cnn", "--data", str(tmp_path / "hand" / "sim_tip_1")]
    args += ["--frames", "0", "12", "--seeds", "0", "--test", "10", "--option", "gd_epochs=3", "--test-views", "5"]
    args += ["--out", str(tmp_path / "views")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    viewed = json.loads((tmp_path / "views" / "calibration_curve.json").read_text())
    assert viewed[0]["test_views"] == {"views": 5, "px": 2} and viewed[0]["score"] != rows[0]["score"]
    for plain, views in zip(rows, viewed):  # the same test frames and fits, and the frame alone scored as before
        assert views["one_view"] == {k: plain[k] for k in views["one_view"]}
    assert (
        "(tiny-cnn, rotation estimated, 5 test views) | 0 |"
        in (tmp_path / "views" / "calibration_curve.md").read_text()
    )
    bad = CliRunner().invoke(app, args[:-2] + ["--test-views", "4", "--out", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "1, 5, 9" in bad.output
    # A calibration that runs past its time budget is a failed row that still says what it was run with.
    args = ["newsensor", "--parent", str(parent), "--data", str(tmp_path / "hand" / "sim_tip_1"), "--frames", "0"]
    args += ["12", "--seeds", "0", "--test", "10", "--option", "time_budget_s=0.001", "--out", str(tmp_path / "cut")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "cut" / "calibration_curve.json").read_text())
    assert rows[1]["method"].startswith("failed: the calibration ran past its time budget"), rows[1]
    assert rows[1]["options"] == {"time_budget_s": 0.001}


def test_shifted_views_move_the_pins_bring_in_black_and_average_the_predictions():
    from training.evaluate import predict_views, shift_frames, view_shifts

    assert view_shifts(1, 2) == [(0, 0)]
    assert sorted(view_shifts(5, 2)) == [(-2, 0), (0, -2), (0, 0), (0, 2), (2, 0)]
    assert len(set(view_shifts(9, 1))) == 9 and (1, -1) in view_shifts(9, 1)
    with pytest.raises(ValueError, match="1, 5, 9"):
        view_shifts(4, 2)
    with pytest.raises(ValueError, match="at least 1 px"):
        view_shifts(5, 0)
    f = np.zeros((1, 6, 6), np.uint8)
    f[0, 2, 3] = 200  # row 2, column 3
    moved = shift_frames(f, 2, -1)  # two columns right, one row up
    assert moved[0, 1, 5] == 200 and moved.sum() == 200 and moved.dtype == np.uint8
    assert shift_frames(f, 3, 0).sum() == 0  # pushed past the edge: gone, not wrapped round

    class Recorder:
        def __init__(self):
            self.seen = []

        def predict_processed(self, frames):
            self.seen.append(frames)
            return np.full((len(frames), 1), float(len(self.seen)))

    rec = Recorder()
    out = predict_views(rec, np.repeat(f, 2, axis=0), views=5, px=1)
    assert len(rec.seen) == 5 and np.array_equal(rec.seen[0], np.repeat(f, 2, axis=0))
    assert out.shape == (2, 1) and np.allclose(out, 3.0)  # the mean of views 1..5


def test_newsensor_options_are_typed_and_a_bad_one_is_named():
    from training.experiments.newsensor import calibration_overrides

    assert calibration_overrides(["gd_epochs=80", "lr=3e-4", "estimate_rotation=false"]) == {
        "gd_epochs": 80,
        "lr": 3e-4,
        "estimate_rotation": False,
    }
    assert calibration_overrides(["gd_convs=1"]) == {"gd_convs": 1}  # a field whose default is None
    for bad, why in (
        ("gd_epoch=80", "FIELD one of"),
        ("gd_epochs", "FIELD one of"),
        ("seed=3", "FIELD one of"),  # --seeds chooses it
        ("gd_epochs=many", "is not a int"),
        ("estimate_rotation=maybe", "is not a bool"),
        ("gd_convs=some", "is not a int | None"),
        ("gd_convs=0", "gd_convs must be at least 1"),
    ):
        with pytest.raises(ValueError, match=why):
            calibration_overrides([bad])
