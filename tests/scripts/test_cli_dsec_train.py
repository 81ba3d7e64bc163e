"""``cmax train --rectify-map``: the flow network trained on DSEC ``events.h5`` files rectified as ``cmax predict
--rectify-map`` rectifies its inputs (a sample's events against a naive rectification and against predict's own
input and flow for the same events), the map recorded for ``--resume`` and predict's warnings, bad input."""

from __future__ import annotations

import warnings

import h5py
import numpy as np
import pytest
import torch

from cmax.result_file import read_result
from eval.simulator import simulate
from learned.dataset import EventWindowDataset
from learned.train import load_checkpoint, model_from_checkpoint
from scripts.cli import main

N = 600
CROP = (32, 64)
TOML = f"""[train]
num_events = {N}
crop = [{CROP[0]}, {CROP[1]}]
num_bins = 5
batch_size = 2
steps = 1
checkpoint_every = 1
"""


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _distort(path, scale: float, shift: tuple[float, float]) -> None:
    """Replace the rectify map in ``path`` by a non-trivial one (the simulator's pinhole gives the identity): a
    scale, a shift and a ripple, so that events move by fractions of a pixel and some leave the image."""
    with h5py.File(path, "r") as f:
        h, w = f["rectify_map"].shape[:2]
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    m = np.stack([x * scale + shift[0] + 0.4 * np.sin(y / 5.0), y * (2 - scale) + shift[1]], axis=-1)
    with h5py.File(path, "w") as f:  # (uncompressed: every such map has the same file size)
        f["rectify_map"] = m.astype(np.float32)  # (DSEC's dtype)


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("dsec_train")
    sim = simulate("indoor_flying", root / "sim", duration_s=0.2, seed=0, progress=False, camera_scale=0.25)
    d = root / "seq"
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(d / "events.h5"), "--calib",
                 str(sim["calib_dir"])]) == 0
    _distort(d / "rectify_map.h5", 1.2, (-2.3, 1.6))  # (a fifth of the events leave the image)
    cfg = root / "cfg.toml"
    cfg.write_text(TOML)
    return sim, d, cfg


def _naive_rectified(events_h5, map_h5, i0: int, i1: int):
    """Events ``[i0, i1)`` of a DSEC file rectified by hand from the two files: (x, y, t_us, p) of those whose
    rectified point lies within half a pixel of the image."""
    with h5py.File(events_h5, "r") as f:
        x = f["events/x"][i0:i1].astype(np.int64)
        y = f["events/y"][i0:i1].astype(np.int64)
        t = f["events/t"][i0:i1].astype(np.int64) + int(f["t_offset"][()])
        p = np.where(f["events/p"][i0:i1] > 0, 1, -1).astype(np.int8)  # (DSEC's 0 / 1)
    with h5py.File(map_h5, "r") as f:
        m = f["rectify_map"][()].astype(np.float64)
    h, w = m.shape[:2]
    xr, yr = [], []
    keep = np.zeros(i1 - i0, dtype=bool)
    for k in range(i1 - i0):
        a, b = m[y[k], x[k], 0], m[y[k], x[k], 1]
        if -0.5 <= a <= w - 0.5 and -0.5 <= b <= h - 0.5:
            keep[k] = True
            xr.append(a)
            yr.append(b)
    return np.float32(xr), np.float32(yr), t[keep], p[keep]


def test_training_samples_are_predicts_rectified_inputs(seq, tmp_path, capsys):
    """A sample of ``cmax train --rectify-map``'s dataset holds the events a naive rectification of the same raw
    events keeps (the ones the map sends outside the image dropped), on the sensor's rectified image; ``cmax predict
    --rectify-map`` of a window centred on those raw events feeds the network the same input: its input span and
    count are the sample's, its flow the network's on the sample's volume."""
    sim, d, cfg = seq
    events, rmap = d / "events.h5", d / "rectify_map.h5"
    run = tmp_path / "run"
    rc, out, err = cli(capsys, "train", "--data", events, "--rectify-map", rmap, "--out", run, "--config", cfg,
                       "--no-progress")
    assert rc == 0, err
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["config"]["rectify_maps"] == [str(rmap.resolve())]
    rc, out, _ = cli(capsys, "info", run / "checkpoint.pt")  # (the grid it trained on, as predict must feed it)
    assert rc == 0 and f"rectify_maps = ['{rmap.resolve()}']" in out
    raw = EventWindowDataset(events, num_events=N, crop=CROP, num_bins=5)
    ds = EventWindowDataset(events, num_events=N, crop=CROP, num_bins=5, rectify_maps=[rmap])
    assert ds.sensor_sizes == raw.sensor_sizes and len(ds) == len(raw) >= 4
    big_h, big_w = ds.sensor_sizes[0]
    with h5py.File(events, "r") as f:
        t_us = f["events/t"][()].astype(np.int64) + int(f["t_offset"][()])
    picked, rows, spans = [], [], []
    for i in range(len(ds)):
        f, start, (x0, y0) = ds.locate(i)
        c = start + N // 2  # the centre of predict's input [c - N // 2, c + N - N // 2) = the sample's events
        if t_us[c] - t_us[c - 1] < 1:
            continue  # (a window's mid time cannot fall between two events of one microsecond)
        s = ds[i]
        x, y, t, p = _naive_rectified(events, rmap, start, start + N)
        assert 0 < len(x) < N  # (the map dropped some events: the comparison sees the drop)
        keep = (x - x0 >= 0) & (x - x0 <= CROP[1] - 1) & (y - y0 >= 0) & (y - y0 <= CROP[0] - 1)
        np.testing.assert_array_equal(s["x"].numpy(), x[keep] - np.float32(x0))
        np.testing.assert_array_equal(s["y"].numpy(), y[keep] - np.float32(y0))
        np.testing.assert_array_equal(s["p"].numpy(), p[keep])
        # the volume's span: the first and last of the events the map kept (predict's input_t0_s, input_t1_s)
        assert round(s["t0_s"] * 1e6) == t[0] and round(s["t1_s"] * 1e6) == t[-1]
        assert not np.array_equal(s["x"].numpy(), raw[i]["x"].numpy())
        spans.append((raw[i]["t0_s"], raw[i]["t1_s"]) != (s["t0_s"], s["t1_s"]))
        picked.append((s, len(x)))
        rows.append(f"{t_us[c - 1]}, {t_us[c]}\n")  # (its mid time between events c - 1 and c: centre c)
    assert len(picked) >= 4 and any(spans)  # (a sample whose first or last raw event the map dropped among them)
    stamps = tmp_path / "windows.txt"
    stamps.write_text("".join(rows))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc, _, err = cli(capsys, "predict", "--checkpoint", run / "checkpoint.pt", "--data", events, "--windows",
                         stamps, "--rectify-map", rmap, "--out", tmp_path / "p.h5", "--no-progress")
    assert rc == 0, err
    assert not [w for w in caught if "was trained on" in str(w.message)]  # (trained as it is fed: no warning)
    r = read_result(tmp_path / "p.h5")
    model = model_from_checkpoint(ckpt).eval()
    bins = int(ckpt["arch"]["num_bins"])
    for k, (s, count) in enumerate(picked):
        assert r.status[k] == "ok" and r.extras["input_num_events"][k] == count
        assert r.extras["input_t0_s"][k] == s["t0_s"] and r.extras["input_t1_s"][k] == s["t1_s"]
        x0, y0 = (int(v) for v in s["crop_origin"])
        with torch.no_grad():
            uv = model(s["volume"].unsqueeze(0))[-1][0].double().numpy()
        want = uv * (bins - 1) / (s["t1_s"] - s["t0_s"])
        np.testing.assert_allclose(r.flow_px_per_s[k][:, y0:y0 + CROP[0], x0:x0 + CROP[1]], want, rtol=1e-5,
                                   atol=1e-3)
    # a checkpoint trained on rectified events fed raw ones, and one trained on raw events fed rectified ones: warned
    with pytest.warns(UserWarning, match=r"trained on rectified events \(DSEC rectify maps: rectify_map.h5"):
        rc, _, err = cli(capsys, "predict", "--checkpoint", run / "checkpoint.pt", "--data", events, "--windows",
                         stamps, "--out", tmp_path / "q.h5", "--no-progress")
    assert rc == 0, err
    rc, _, err = cli(capsys, "train", "--data", events, "--out", tmp_path / "raw", "--config", cfg, "--no-progress")
    assert rc == 0, err
    with pytest.warns(UserWarning, match=r"trained on raw \(unrectified\) events and is fed rectified ones"):
        rc, _, err = cli(capsys, "predict", "--checkpoint", tmp_path / "raw" / "checkpoint.pt", "--data", events,
                         "--windows", stamps, "--rectify-map", rmap, "--out", tmp_path / "s.h5", "--no-progress")
    assert rc == 0, err
    # the weights-only export keeps the setting (names only), and so the warning
    rc, _, err = cli(capsys, "train", "--data", events, "--rectify-map", rmap, "--out", run, "--resume", "--steps", 2,
                     "--export", tmp_path / "w.pt", "--no-progress")
    assert rc == 0, err
    assert load_checkpoint(tmp_path / "w.pt")["config"]["rectify_maps"] == ["rectify_map.h5"]


def test_resume_checks_the_map_by_content(seq, tmp_path, capsys):
    """A resume with another sequence's map (DSEC's maps all share their name and size) or without the map is
    refused, naming rectify_maps; the same map moved elsewhere resumes."""
    sim, d, cfg = seq
    events, rmap = d / "events.h5", d / "rectify_map.h5"
    run = tmp_path / "run"
    assert cli(capsys, "train", "--data", events, "--rectify-map", rmap, "--out", run, "--config", cfg,
               "--no-progress")[0] == 0
    other = tmp_path / "other" / "rectify_map.h5"
    other.parent.mkdir()
    other.write_bytes(rmap.read_bytes())
    _distort(other, 1.01, (0.7, -0.4))
    assert other.stat().st_size == rmap.stat().st_size
    rc, _, err = cli(capsys, "train", "--data", events, "--rectify-map", other, "--out", run, "--resume", "--steps", 2,
                     "--no-progress")
    assert rc == 2 and "trained with another config (rectify_maps: checkpoint" in err, err
    rc, _, err = cli(capsys, "train", "--data", events, "--out", run, "--resume", "--steps", 2, "--config", cfg,
                     "--no-progress")
    assert rc == 2 and "rectify_maps: checkpoint" in err and "now None" in err, err
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 1
    moved = tmp_path / "moved" / "rectify_map.h5"
    moved.parent.mkdir()
    moved.write_bytes(rmap.read_bytes())
    rc, out, err = cli(capsys, "train", "--data", events, "--rectify-map", moved, "--out", run, "--resume", "--steps",
                       2, "--no-progress")
    assert rc == 0 and "steps 1 -> 2" in out, err
    # without --rectify-map, a resume takes the run's own config.json: its map
    rc, out, err = cli(capsys, "train", "--data", events, "--out", run, "--resume", "--steps", 3, "--no-progress")
    assert rc == 0 and "steps 2 -> 3" in out, err


def test_bad_rectify_maps_are_named(seq, tmp_path, capsys):
    sim, d, cfg = seq
    events, rmap = d / "events.h5", d / "rectify_map.h5"

    def train(*argv):
        return cli(capsys, "train", "--out", tmp_path / "run", "--config", cfg, "--no-progress", *argv)

    rc, _, err = train("--data", events, events, "--rectify-map", rmap)
    assert rc == 2 and "--rectify-map needs one rectify_map.h5 per --data file (2), got 1" in err, err
    small = tmp_path / "small.h5"
    with h5py.File(small, "w") as f:
        f["rectify_map"] = np.zeros((20, 30, 2), dtype=np.float32)
    rc, _, err = train("--data", events, "--rectify-map", small)
    assert rc == 2 and "cmax train --rectify-map" in err and "rectify_map is 20 x 30 (H x W)" in err, err
    rc, _, err = train("--data", sim["data"], "--rectify-map", rmap)
    assert rc == 2 and "cmax train --rectify-map" in err and "an MVSEC-format file" in err, err
    rc, _, err = train("--data", events, "--rectify-map", tmp_path / "none.h5")
    assert rc == 2 and "--rectify-map" in err and "no such file" in err, err
    rc, _, err = train("--data", sim["data"], "--model", "egodepth", "--rectify-map", rmap)
    assert rc == 2 and "--rectify-map applies to --model flow" in err, err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    # the dataset's own checks, as a config file or the API reaches them
    with pytest.raises(ValueError, match="2 rectify maps for 1 data files"):
        EventWindowDataset(events, num_events=N, crop=CROP, rectify_maps=[rmap, rmap])
    from learned.train_egodepth import EgoDepthConfig

    with pytest.raises(ValueError, match="rectify_maps .*is a flow-network setting"):
        EgoDepthConfig(rectify_maps=[str(rmap)])


def test_a_teacher_on_the_other_grid_is_refused(seq, tmp_path, capsys):
    """With rectified samples the teacher's flows must be on the rectified grid (cmax solve --rectify-map), and
    without, not."""
    sim, d, cfg = seq
    events, rmap = d / "events.h5", d / "rectify_map.h5"
    raw_teacher = tmp_path / "t.h5"
    rc, _, err = cli(capsys, "solve", events, "--window-events", N, "--out", raw_teacher, "--no-progress",
                     "--set", "max_iter=(2, 2, 2, 2)")
    assert rc == 0, err
    with pytest.raises(ValueError, match="holds flows on the raw grid, the samples are rectified events"):
        EventWindowDataset(events, num_events=N, crop=CROP, teacher_files=[raw_teacher], rectify_maps=[rmap])
    EventWindowDataset(events, num_events=N, crop=CROP, teacher_files=[raw_teacher])
    rect_teacher = tmp_path / "tr.h5"
    rc, _, err = cli(capsys, "solve", events, "--window-events", N, "--rectify-map", rmap, "--out", rect_teacher,
                     "--no-progress", "--set", "max_iter=(2, 2, 2, 2)")
    assert rc == 0, err
    EventWindowDataset(events, num_events=N, crop=CROP, teacher_files=[rect_teacher], rectify_maps=[rmap])
    with pytest.raises(ValueError, match="holds flows on the rectified grid, the samples are raw events"):
        EventWindowDataset(events, num_events=N, crop=CROP, teacher_files=[rect_teacher])
