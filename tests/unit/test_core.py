"""Core: contact targets, safe frame decoding, the shared preprocessing pipeline and the dataset reader."""

import json
import struct
import zlib

import cv2
import numpy as np
import pytest
import torch

from tactile.dataset import (
    DatasetError,
    TactileDataset,
    merged_target_spec,
    read_sensor_folder,
    split_indices,
)
from tactile.frames import FrameError, decode_frame, encode_png, frame_dimensions
from tactile.preprocess import PreprocessParams, is_processed, preprocess, to_tensor
from tactile.targets import DEFAULT_TARGET_NAMES, TargetSpec


# ---------------------------------------------------------------- targets
def test_target_spec_round_trip_and_bounds():
    spec = TargetSpec(names=("z", "Fz"), ranges={"z": (0.5, 6.0), "Fz": (0.0, 10.0)})
    v = np.array([[0.5, 0.0], [6.0, 10.0], [3.25, 5.0]], np.float32)
    n = spec.normalise(v)
    np.testing.assert_allclose(n, [[-1, -1], [1, 1], [0, 0]], atol=1e-6)
    np.testing.assert_allclose(spec.denormalise(n), v, atol=1e-5)
    assert spec.units == {"z": "mm", "Fz": "N"}
    assert np.isnan(spec.normalise(np.array([np.nan, 1.0]))[0])
    assert TargetSpec.model_validate_json(spec.model_dump_json()) == spec


@pytest.mark.parametrize(
    "names,ranges",
    [(("q",), {"q": (0, 1)}), (("z",), {}), (("z",), {"z": (1, 1)}), (("z", "z"), {"z": (0, 1)}), ((), {})],
)
def test_target_spec_rejects_bad(names, ranges):
    with pytest.raises(ValueError):
        TargetSpec(names=names, ranges=ranges)


# ---------------------------------------------------------------- frames
def _png(img):
    return encode_png(img)


def _png_claiming(width, height, depth=8):
    ihdr = struct.pack(">IIBBBBB", width, height, depth, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))


def test_decode_grey_colour_and_jpeg():
    grey = (np.arange(64 * 48) % 256).astype(np.uint8).reshape(48, 64)
    out = decode_frame(_png(grey))
    assert out.shape == (48, 64) and np.array_equal(out, grey)
    colour = np.dstack([grey, grey, grey])
    assert decode_frame(_png(colour)).shape == (48, 64, 3)
    jpg = cv2.imencode(".jpg", grey)[1].tobytes()
    assert frame_dimensions(jpg) == (64, 48, 8)
    assert decode_frame(jpg).shape == (48, 64)


@pytest.mark.parametrize(
    "data,msg",
    [
        (b"", "empty"),
        (b"hello world, not an image", "neither PNG nor JPEG"),
        (_png_claiming(60000, 60000), "limit"),
        (_png_claiming(0, 10), "0x10"),
        (_png_claiming(32, 32, depth=16), "16-bit"),
    ],
)
def test_decode_refuses_bad_frames(data, msg):
    with pytest.raises(FrameError, match=msg):
        decode_frame(data)


def test_huge_header_refused_without_decoding(monkeypatch):
    calls = []
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(1))
    with pytest.raises(FrameError):
        decode_frame(_png_claiming(60000, 60000))
    assert calls == []


def test_truncated_png_refused():
    data = _png(np.full((64, 64), 200, np.uint8))
    with pytest.raises(FrameError):
        decode_frame(data[: len(data) // 2])
    with pytest.raises(FrameError):
        decode_frame(data[:20])


def test_sixteen_bit_png_refused():
    img16 = (np.arange(32 * 32, dtype=np.uint16) * 50).reshape(32, 32)
    with pytest.raises(FrameError, match="16-bit"):
        decode_frame(cv2.imencode(".png", img16)[1].tobytes())


# ---------------------------------------------------------------- preprocessing
def _raw_camera_frame(h=480, w=640, seed=0):
    """A grey camera-like frame: bright blobs on a smooth background (has many grey levels)."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 60, np.uint8)
    for _ in range(300):
        cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), 5, 200, -1)
    return cv2.GaussianBlur(img, (7, 7), 2)


def test_raw_frame_gets_the_whole_pipeline():
    params = PreprocessParams(size=128, bbox=(100, 20, 540, 460), thresh=(61, 5), circle_mask_radius=210)
    raw = _raw_camera_frame()
    assert not is_processed(raw)
    out = preprocess(raw, params)
    assert out.shape == (128, 128) and out.dtype == np.uint8
    assert set(np.unique(out)) <= {0, 255}  # thresholded
    assert out[0, 0] == 0 and out[-1, -1] == 0  # corners outside the circle mask
    # colour camera frames are converted to grey first and give the same result
    assert np.array_equal(preprocess(cv2.cvtColor(raw, cv2.COLOR_GRAY2BGR), params), out)


def test_processed_frame_is_only_resized():
    params = PreprocessParams(size=64, bbox=(0, 0, 10, 10), thresh=(61, 5), circle_mask_radius=3)
    binary = np.zeros((200, 210), np.uint8)
    binary[50:150, 60:160] = 255
    assert is_processed(binary)
    out = preprocess(binary, params)
    assert np.array_equal(out, cv2.resize(binary, (64, 64), interpolation=cv2.INTER_AREA))
    # pinned modes override the content rule
    assert not np.array_equal(preprocess(binary, params.with_overrides(input_mode="raw", bbox=None)), out)


def test_crop_box_larger_than_frame_is_a_frame_error():
    with pytest.raises(FrameError, match="crop box"):
        preprocess(_raw_camera_frame(100, 100), PreprocessParams(bbox=(0, 0, 400, 400)))


def test_bad_images_raise_frame_error():
    p = PreprocessParams()
    with pytest.raises(FrameError):
        preprocess(np.zeros((0, 0), np.uint8), p)
    with pytest.raises(FrameError):
        preprocess(np.zeros((10, 10), np.uint16), p)
    with pytest.raises(FrameError):
        preprocess(np.zeros((10, 10, 2), np.uint8), p)


def test_params_are_serialisable_and_validated(tmp_path):
    p = PreprocessParams(size=96, bbox=(1, 2, 30, 40), thresh=(11, 3), circle_mask_radius=12.5)
    assert PreprocessParams.model_validate_json(p.model_dump_json()) == p
    with pytest.raises(ValueError):
        PreprocessParams(thresh=(10, 5))
    with pytest.raises(ValueError):
        PreprocessParams(bbox=(5, 5, 1, 1))
    sidecar = tmp_path / "processed_image_params.json"
    sidecar.write_text(
        json.dumps(
            {"type": "midi", "gray": True, "bbox": [1, 2, 30, 40], "thresh": [11, 3], "circle_mask_radius": 12.5}
        )
    )
    assert PreprocessParams.from_bristol_json(sidecar, size=96) == p


# ---------------------------------------------------------------- dataset reader
def _write_folder(root, n=12, forces=True, seed=0):
    rng = np.random.default_rng(seed)
    (root / "processed_images").mkdir(parents=True)
    cols = ["sensor_image", "pose_z", "pose_Rx", "pose_Ry"] + (["force_x", "force_y", "force_z"] if forces else [])
    lines = [",".join(cols)]
    for i in range(n):
        img = np.zeros((60, 60), np.uint8)
        cv2.circle(img, (30, 30), 5 + i, 255, -1)
        cv2.imwrite(str(root / "processed_images" / f"image_{i + 1}.png"), img)
        vals = [rng.uniform(0.5, 6), rng.uniform(-25, 25), rng.uniform(-25, 25)] + (
            [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(0, 10)] if forces else []
        )
        lines.append(",".join([f"image_{i + 1}.png"] + [f"{v:.6f}" for v in vals]))
    (root / "targets_images.csv").write_text("\n".join(lines) + "\n")
    collect = {"pose_llims": [0, 0, 0.5, -25, -25, 0], "pose_ulims": [0, 0, 6, 25, 25, 0]}
    if forces:
        collect |= {"force_llims": [-3, -3, 0], "force_ulims": [3, 3, 10]}
    (root / "collect_params.json").write_text(json.dumps(collect))
    (root / "processed_image_params.json").write_text(
        json.dumps({"bbox": [0, 0, 60, 60], "thresh": [11, 5], "circle_mask_radius": 30})
    )
    return root


def test_reader_present_targets_and_ranges(tmp_path):
    a = read_sensor_folder(_write_folder(tmp_path / "tipA"))
    b = read_sensor_folder(_write_folder(tmp_path / "tipB", forces=False))
    assert a.present == DEFAULT_TARGET_NAMES and b.present == ("z", "Rx", "Ry")
    assert a.ranges["Fz"] == (0.0, 10.0) and a.ranges["z"] == (0.5, 6.0)
    assert np.isnan(b.values[:, 3:]).all() and np.isfinite(b.values[:, :3]).all()
    spec = merged_target_spec([a, b])
    assert spec.names == DEFAULT_TARGET_NAMES


def test_combined_dataset_masks_absent_targets_and_keeps_sensor(tmp_path):
    a = read_sensor_folder(_write_folder(tmp_path / "tipA"))
    b = read_sensor_folder(_write_folder(tmp_path / "tipB", forces=False))
    spec = merged_target_spec([a, b])
    ds = TactileDataset([(a, range(12)), (b, [0, 1, 2])], spec, a.preprocess.with_overrides(size=32))
    assert len(ds) == 15 and ds.sensor_ids == ["tipA", "tipB"]
    x, y, m, s = ds[13]
    assert x.shape == (1, 32, 32) and x.dtype == torch.float32
    assert m.tolist() == [1, 1, 1, 0, 0, 0] and y[3:].tolist() == [0, 0, 0] and s == 1
    assert torch.all(y.abs() <= 1.0)


def test_split_is_seeded_disjoint_and_complete():
    tr, va = split_indices(100, 0.2, seed=3)
    assert len(va) == 20 and set(tr).isdisjoint(va) and set(tr) | set(va) == set(range(100))
    assert np.array_equal(split_indices(100, 0.2, 3)[1], va)
    assert not np.array_equal(split_indices(100, 0.2, 4)[1], va)


def test_shift_augmentation_moves_but_keeps_content(tmp_path):
    a = read_sensor_folder(_write_folder(tmp_path / "tipA"))
    spec = merged_target_spec([a])
    plain = TactileDataset([(a, [11])], spec, a.preprocess.with_overrides(size=48))
    aug = TactileDataset([(a, [11])], spec, a.preprocess.with_overrides(size=48), max_shift=3, seed=1)
    xs = [aug[0][0] for _ in range(8)]
    assert any(not torch.equal(x, plain[0][0]) for x in xs)
    # a shift of at most 3 px cannot push the centred disc out: white mass is (nearly) conserved
    for x in xs:
        assert abs(float(x.sum()) - float(plain[0][0].sum())) < 0.02 * float(plain[0][0].sum())
    assert torch.equal(aug[0][1], plain[0][1])  # labels untouched


@pytest.mark.parametrize("breakage", ["no_csv", "no_targets", "no_images", "bad_image", "empty_csv"])
def test_reader_clear_errors(tmp_path, breakage):
    root = _write_folder(tmp_path / "tip")
    if breakage == "no_csv":
        (root / "targets_images.csv").unlink()
    elif breakage == "no_targets":
        (root / "targets_images.csv").write_text("sensor_image,other\nimage_1.png,1\n")
    elif breakage == "no_images":
        for p in (root / "processed_images").iterdir():
            p.unlink()
    elif breakage == "empty_csv":
        (root / "targets_images.csv").write_text("sensor_image,pose_z\n")
    elif breakage == "bad_image":
        (root / "processed_images" / "image_3.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError) as e:
        folder = read_sensor_folder(root)
        TactileDataset([(folder, range(len(folder)))], merged_target_spec([folder]), folder.preprocess)
    assert str(root) in str(e.value) or "image_3" in str(e.value)


def test_train_and_serve_tensors_identical_on_real_frames(real_data):
    """The tensor a model sees at training time equals, bit for bit, the one built from the frame's bytes at serve time."""
    folder = read_sensor_folder(real_data / "franka_tactip_1", limit=20)
    params = folder.preprocess.with_overrides(size=128)
    ds = TactileDataset([(folder, range(20))], merged_target_spec([folder]), params)
    served = [preprocess(decode_frame(p.read_bytes()), params) for p in folder.frame_paths]
    batch = to_tensor(served)
    train = torch.stack([ds[i][0] for i in range(20)])
    assert batch.shape == train.shape == (20, 1, 128, 128)
    assert torch.equal(batch, train)


def test_real_folders_read(real_data):
    for name, z in (("franka_tactip_1", (0.5, 6.0)), ("cr_tactip", (1.0, 5.0))):
        f = read_sensor_folder(real_data / name)
        assert len(f) == 3000 and f.present == ("z", "Rx", "Ry") and f.ranges["z"] == z
        assert f.preprocess.bbox is not None and f.preprocess.thresh == (61, 5)


def test_safetensors_whose_header_length_looks_like_pickle_magic_loads(tmp_path):
    """A valid file can start with 0x80 (header length 128 mod 256): it must not be mistaken for a pickle."""
    from safetensors.torch import save

    from tactile.checkpoint import read_weights

    for name_len in range(1, 400):
        blob = save({"w" * name_len: torch.zeros(2)})
        if blob[:1] == b"\x80":
            break
    else:
        pytest.fail("no header of length 128 mod 256 found")
    p = tmp_path / "model.safetensors"
    p.write_bytes(blob)
    assert torch.equal(read_weights(p)["w" * name_len], torch.zeros(2))


def test_weights_load_from_the_verified_bytes_and_refuse_pickles_there_too(tmp_path):
    """The service loads the exact bytes the store verified; the in-memory path has the same refusals."""
    import pickle

    from tactile.checkpoint import CheckpointError, load_model, read_manifest, save_checkpoint
    from tactile.models import create_model

    model = create_model("simple_cnn", image_size=32, num_targets=3, filters=4, fc_units=8)
    from tactile.checkpoint import CheckpointMeta

    meta = CheckpointMeta(
        arch="simple_cnn",
        config=model.config,
        preprocess=PreprocessParams(size=32),
        targets=TargetSpec(names=("z", "Rx", "Ry"), ranges={"z": (0, 6), "Rx": (-25, 25), "Ry": (-25, 25)}),
    )
    out = save_checkpoint(model, meta, tmp_path / "ckpt")
    data = (out / "model.safetensors").read_bytes()
    from_bytes = load_model(data, read_manifest(out))
    from_file = load_model(out / "model.safetensors", read_manifest(out))
    x = torch.rand(2, 1, 32, 32)
    assert torch.equal(from_bytes(x), from_file(x))
    with pytest.raises(CheckpointError, match="pickle"):
        load_model(pickle.dumps({"w": 1}, protocol=2), read_manifest(out))
    with pytest.raises(CheckpointError, match="truncated|not a safetensors"):
        load_model(data[:5], read_manifest(out))


# ---------------------------------------------------------------- JPEG copies and sidecar names
def _pin_frame(h=445, w=440, seed=0):
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.uint8)
    for _ in range(300):
        cv2.circle(
            img, (int(rng.integers(10, w - 10)), int(rng.integers(10, h - 10))), int(rng.integers(3, 7)), 255, -1
        )
    return img


@pytest.mark.parametrize("quality", [50, 75, 95])
def test_a_jpeg_copy_of_a_processed_frame_is_still_processed_and_gives_nearly_the_same_input(quality):
    png = _pin_frame()
    ok, buf = cv2.imencode(".jpg", png, [cv2.IMWRITE_JPEG_QUALITY, quality])
    jpeg = decode_frame(buf.tobytes())
    assert not np.all((jpeg == 0) | (jpeg == 255))  # the codec did change the pixels
    assert is_processed(jpeg)
    params = PreprocessParams(size=128, bbox=(0, 0, 600, 600), thresh=(11, 5), circle_mask_radius=200)
    a, b = preprocess(png, params), preprocess(jpeg, params)  # bbox/threshold/mask must be skipped for both
    assert a.shape == b.shape == (128, 128)
    assert np.abs(a.astype(int) - b.astype(int)).mean() < 2.0


def test_a_raw_grey_camera_frame_is_not_mistaken_for_a_processed_one():
    from tactile.sim import hand_fingertips, render_frames

    tip = hand_fingertips(1, seed=0)[0]
    raw = render_frames(tip, np.zeros((1, 6)) + [0, 0, 2.0, 0, 0, 0], rng=0, raw=True)[0]
    assert not is_processed(raw)
    ok, buf = cv2.imencode(".jpg", raw, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert not is_processed(decode_frame(buf.tobytes()))


def test_the_older_sidecar_name_is_read_and_a_folder_without_one_warns(tmp_path):
    from tactile.dataset import DatasetWarning

    old = _write_folder(tmp_path / "old")
    (old / "processed_image_params.json").rename(old / "process_image_params.json")
    f = read_sensor_folder(old, size=32)
    assert f.preprocess.thresh == (11, 5) and f.preprocess.circle_mask_radius == 30
    bare = _write_folder(tmp_path / "bare")
    (bare / "processed_image_params.json").unlink()
    with pytest.warns(DatasetWarning, match="process_image_params.json"):
        g = read_sensor_folder(bare, size=32)
    assert g.preprocess.thresh is None


def test_rotate_deg_turns_the_skin_before_the_resize():
    """A quarter turn of a processed frame is exactly np.rot90 of its pixels (about the centre, counter-clockwise);
    0 and 360 leave the frame as it was; a raw frame is turned after its crop, so the crop box stays the sensor's."""
    rng = np.random.default_rng(0)
    frame = np.where(rng.random((64, 64)) > 0.5, 255, 0).astype(np.uint8)
    base = PreprocessParams(size=64)
    same = preprocess(frame, base)
    assert np.array_equal(preprocess(frame, base.with_overrides(rotate_deg=360.0)), same)
    turned = preprocess(frame, base.with_overrides(rotate_deg=90.0))
    assert np.array_equal(turned, np.rot90(same))
    assert not np.array_equal(turned, same)
    # A turned processed frame keeps its pins' area at every angle: the same white within 1 %, also for a quarter
    # turn of a frame whose width and height differ by an odd number (every edge sampled halfway between pixels).
    pins = np.zeros((64, 65), np.uint8)
    for y in range(6, 60, 6):
        for x in range(6, 60, 6):
            if (y - 31.5) ** 2 + (x - 32) ** 2 < 26**2:
                cv2.circle(pins, (x, y), 2, 255, -1)
    white = [preprocess(pins, base.with_overrides(rotate_deg=d)).mean() for d in (0.0, 33.0, 90.0, 117.5, 270.0)]
    assert max(white) / min(white) < 1.01, white
    raw = (rng.random((100, 120)) * 200).astype(np.uint8)
    p = PreprocessParams(size=32, bbox=(10, 0, 110, 100))
    assert np.array_equal(preprocess(raw, p.with_overrides(rotate_deg=-90.0)), np.rot90(preprocess(raw, p), k=-1))


def test_gamma_brightens_the_grey_pin_edges_and_leaves_black_white_and_binary_frames_alone():
    """``gamma`` maps the processed frame's grey levels last: below 1 the partly covered edge pixels brighten (the
    pins look larger), 0 and 255 stay; a raw frame thresholded at the model's size is binary, so it is untouched;
    it is a sensor override, range-checked."""
    from tactile.preprocess import OverrideError, apply_gamma, validate_overrides

    pins = np.zeros((64, 64), np.uint8)
    for y in range(8, 60, 8):
        for x in range(8, 60, 8):
            cv2.circle(pins, (x, y), 2, 255, -1)
    base = PreprocessParams(size=24)  # 64 -> 24 px: the pins' edges come out grey
    plain, bright = preprocess(pins, base), preprocess(pins, base.with_overrides(gamma=0.5))
    edge = (plain > 0) & (plain < 255)
    assert edge.any() and np.all(bright[edge] > plain[edge])
    assert np.array_equal(bright[~edge], plain[~edge])
    assert np.all(preprocess(pins, base.with_overrides(gamma=1.5)) <= plain)
    assert np.array_equal(apply_gamma(plain, 0.5), bright) and apply_gamma(plain, 1.0) is plain
    raw = (np.random.default_rng(1).random((80, 80)) * 255).astype(np.uint8)
    thresholded = PreprocessParams(size=40, thresh=(11, 2), input_mode="raw")
    assert np.array_equal(preprocess(raw, thresholded.with_overrides(gamma=0.5)), preprocess(raw, thresholded))
    assert validate_overrides({"gamma": 0.6}).gamma == 0.6
    for bad in (0.0, 0.1, 9.0, float("nan")):
        with pytest.raises(OverrideError, match="gamma"):
            validate_overrides({"gamma": bad})


def test_rotate_deg_is_a_sensor_override_and_is_range_checked():
    from tactile.preprocess import OverrideError, validate_overrides

    assert validate_overrides({"rotate_deg": 125.0}).rotate_deg == 125.0
    with pytest.raises(OverrideError, match="rotate_deg"):
        validate_overrides({"rotate_deg": 1000})
