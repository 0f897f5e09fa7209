"""Calibration jobs on a store shared by several service processes (``tactile-serve --ray`` replicas): a job runs
once, not once per replica (service/job_claims.py), a sensor has one job whichever replica it was uploaded through,
an idle replica takes jobs uploaded through a busy one, a cancel through any replica stops the worker, and a new
replica does not fail a job another replica is running."""

from __future__ import annotations

import json
import multiprocessing
import subprocess
import sys
import time

import numpy as np

from model_store import ModelStore
from model_store.calibrations import CalibrationJobs
from service import job_claims
from support import AUTH, build_default_model, make_settings, running, wait_for
from support import frames as tip_frames
from tactile.calibration import ENV_TEST_HOLD

COLUMNS = ["pose_z", "pose_Rx", "pose_Ry", "force_x", "force_y", "force_z"]


def _files(n: int = 12):
    fr = tip_frames(n, seed=4)
    names = [f"image_{i}.png" for i in range(n)]
    rng = np.random.default_rng(0)
    rows = ["sensor_image," + ",".join(COLUMNS)]
    for name in names:
        rows.append(
            name + "," + ",".join(f"{x:.4f}" for x in rng.uniform([0.5, -5, -5, -0.5, -0.5, 1], [4, 5, 5, 0.5, 0.5, 8]))
        )
    csv = ("\n".join(rows) + "\n").encode()
    return [("targets", ("targets.csv", csv, "text/csv"))] + [
        ("frames", (n, f, "image/png")) for n, f in zip(names, fr)
    ]


def _claim_in_child(job_dir: str, barrier, results) -> None:
    barrier.wait()
    results.put(job_claims.try_claim(__import__("pathlib").Path(job_dir)))


def test_of_processes_racing_for_one_job_exactly_one_claims_it(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    n = 6
    barrier, results = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_claim_in_child, args=(str(tmp_path), barrier, results)) for _ in range(n)]
    for p in procs:
        p.start()
    got = [results.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(30)
    assert sorted(got) == [False] * (n - 1) + [True]
    claim = json.loads((tmp_path / job_claims.CLAIM).read_text())
    assert claim["pid"] in [p.pid for p in procs]
    assert job_claims.claim_alive(tmp_path) is False  # its owner has exited
    assert job_claims.claim_alive(tmp_path / "none") is None


def test_two_replicas_on_one_store_run_each_job_once(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV_TEST_HOLD, "60")  # a worker holds its job in "running" until it is cancelled
    default_dir = build_default_model(tmp_path / "default")
    kw = dict(calibration_min_frames=10, calibration_niceness=0)
    files = _files()
    with (
        running(make_settings(tmp_path, default_dir, **kw)) as a,
        running(make_settings(tmp_path, default_dir, **kw)) as b,
    ):
        managers = {"a": a.app.state.calibrations, "b": b.app.state.calibrations}
        first = a.post("/v1/sensors/sim_tip_0/calibrations", headers=AUTH, files=files)
        assert first.status_code == 202, first.text
        job = first.json()["id"]
        # The same sensor through the other replica: one job per sensor, whichever replica has it.
        r = b.post("/v1/sensors/sim_tip_0/calibrations", headers=AUTH, files=files)
        assert r.status_code == 409 and job in r.json()["error"]
        wait_for(lambda: b.get(f"/v1/calibrations/{job}").json()["status"] == "running", 60, what="job 1 running")
        time.sleep(2.5)  # more than two idle scans of the other replica's queue
        runners = [k for k, m in managers.items() if m._current == job]
        assert len(runners) == 1, runners
        busy, idle = runners[0], "b" if runners[0] == "a" else "a"
        # A second job uploaded through the busy replica is taken by the idle one.
        client = {"a": a, "b": b}
        second = client[busy].post("/v1/sensors/sim_tip_1/calibrations", headers=AUTH, files=files).json()["id"]
        wait_for(lambda: managers[idle]._current == second, 30, what="the idle replica takes job 2")
        assert managers[busy]._current == job
        jobs = CalibrationJobs(tmp_path / "store")
        wait_for(lambda: jobs.get(second)["status"] == "running", 60, what="job 2 running")
        assert jobs.get(job)["pid"] != jobs.get(second)["pid"]
        # A cancel through the replica that does not run the job reaches the worker through the store.
        r = client[idle].delete(f"/v1/calibrations/{job}", headers=AUTH)
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        wait_for(lambda: managers[busy]._current is None, 30, what="the worker of job 1 ends")
        client[busy].delete(f"/v1/calibrations/{second}", headers=AUTH)
        wait_for(lambda: managers[idle]._current is None, 30, what="the worker of job 2 ends")
        assert {jobs.get(j)["status"] for j in (job, second)} == {"cancelled"}
        assert ModelStore(tmp_path / "store").list_models() == ["default"]


def test_a_new_replica_leaves_a_job_another_replica_runs(tmp_path):
    default_dir = build_default_model(tmp_path / "default")
    settings = make_settings(tmp_path, default_dir)
    ModelStore(settings.store)
    jobs = CalibrationJobs(settings.store)
    # Two jobs "running": one claimed by a live process of this host (another replica), one by a dead one.
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        alive = jobs.create("sim_tip_0", b"sensor_image,pose_z\n", {})
        dead = jobs.create("sim_tip_1", b"sensor_image,pose_z\n", {})
        for rec, pid in ((alive, other.pid), (dead, 2**22 + 12345)):
            jobs.update(rec["id"], status="running")
            claim = {**job_claims.owner(), "pid": pid, "replica": "r", "at": time.time()}
            (jobs.path(rec["id"]) / job_claims.CLAIM).write_text(json.dumps(claim))
        with running(settings) as c:
            assert c.get(f"/v1/calibrations/{alive['id']}").json()["status"] == "running"
            j = c.get(f"/v1/calibrations/{dead['id']}").json()
            assert j["status"] == "failed" and "stopped while this calibration was running" in j["error"]
    finally:
        other.kill()
        other.wait()
