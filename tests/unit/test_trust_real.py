"""The registration shift score on the two real TacTip sensors: a small model trained here on cr_tactip rates its
held-out frames in distribution and franka_tactip_1 (on which its tilt error is several times larger) shifted.
Skips without the real data (tests/conftest.py)."""

from __future__ import annotations

import numpy as np

from tactile.dataset import load_processed_frames, merged_target_spec, read_sensor_folder
from tactile.predictor import Predictor


def test_shift_score_tells_the_franka_sensor_from_held_out_cr_frames(real_data):
    from training.trainer import TrainConfig, fit, load_folders, make_parts

    folders = load_folders([real_data / "cr_tactip"], size=32, targets=("z", "Rx", "Ry"), limit=1200)
    train, val = make_parts(folders, 0.5, 0)
    cfg = TrainConfig(arch="simple_cnn_lite", epochs=6, batch_size=32, progress=False, threads=1)
    res = fit(cfg, train, val, merged_target_spec(folders, ("z", "Rx", "Ry")), folders[0].preprocess)
    p = Predictor(res.model, res.meta)
    assert "mean_embedding_null" in p.meta.reference

    cr = folders[0]
    val_idx = val[0][1]
    fr = read_sensor_folder(real_data / "franka_tactip_1", targets=("z", "Rx", "Ry"), size=32, limit=400)
    x_fr = load_processed_frames(fr, p.params)
    tilt = lambda pred, truth: float(np.nanmean(np.abs(pred[:, 1:] - truth[:, 1:])))
    x_cr = load_processed_frames(cr, p.params, val_idx)
    err_cr, err_fr = tilt(p.predict_processed(x_cr), cr.values[val_idx]), tilt(p.predict_processed(x_fr), fr.values)
    assert err_fr > 3 * err_cr, (err_cr, err_fr)  # the model is badly wrong on franka

    rng = np.random.default_rng(0)
    for _ in range(5):
        cr_sample = x_cr[np.sort(rng.choice(len(x_cr), 16, replace=False))]
        fr_sample = x_fr[np.sort(rng.choice(len(x_fr), 16, replace=False))]
        a, b = p.shift_score(cr_sample), p.shift_score(fr_sample)
        assert a["level"] == "in-distribution", a
        assert b["level"] in ("shifted", "far"), b
        assert b["score"] > a["details"]["thresholds"]["shifted"] > a["score"]
