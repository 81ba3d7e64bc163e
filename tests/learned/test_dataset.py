"""learned.dataset: sampling, cropping, volume, collate, DataLoader workers after numba, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from cmax.mvsec import MvsecData, write_mvsec_data
from cmax.volume import event_volume as cmax_volume
from eval.simulator import simulate
from learned.dataset import EventWindowDataset, collate_event_windows
from learned.losses import flow_loss
from learned.network import FlowNet
from learned.volume import event_volume

N = 2000
CROP = (64, 96)


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    paths = simulate("rotation", out, duration_s=0.1, seed=0, progress=False, camera_scale=0.5)
    return paths["data"]


def test_samples_and_central_crop(sim_file):
    data = MvsecData(sim_file)
    big_h, big_w = data.sensor_size
    ds = EventWindowDataset(sim_file, num_events=N, crop=CROP, num_bins=5, seed=0)
    assert len(ds) == data.num_events // N
    i = 2
    f, start, (x0, y0) = ds.locate(i)
    assert (f, start) == (0, i * N)
    assert (x0, y0) == ((big_w - CROP[1]) // 2, (big_h - CROP[0]) // 2)
    s = ds[i]
    ev = data.events(start, start + N)
    keep = (ev.x >= x0) & (ev.x <= x0 + CROP[1] - 1) & (ev.y >= y0) & (ev.y <= y0 + CROP[0] - 1)
    np.testing.assert_array_equal(s["x"].numpy(), ev.x[keep] - x0)
    np.testing.assert_array_equal(s["y"].numpy(), ev.y[keep] - y0)
    np.testing.assert_array_equal(s["pol"].numpy(), (ev.p[keep] <= 0).astype(np.int64))
    assert s["t0_s"] == ev.t[0] and s["t1_s"] == ev.t[-1]
    np.testing.assert_allclose(s["tau"].numpy(), (ev.t[keep] - ev.t[0]) / (ev.t[-1] - ev.t[0]), atol=1e-7)
    assert s["volume"].shape == (5, *CROP) and s["volume"].dtype == torch.float32
    want = event_volume(s["x"], s["y"], torch.tensor(ev.t[keep]), s["p"], 5, *CROP, t0_s=ev.t[0], t1_s=ev.t[-1])
    torch.testing.assert_close(s["volume"], want)
    assert 0 < s["x"].shape[0] < N


def test_random_crop_and_start_are_seeded(sim_file):
    kw = dict(num_events=N, crop=CROP, num_bins=3, random_crop=True, random_start=True)
    a = EventWindowDataset(sim_file, seed=1, **kw)
    b = EventWindowDataset(sim_file, seed=1, **kw)
    c = EventWindowDataset(sim_file, seed=2, **kw)
    la = [a.locate(i) for i in range(len(a))]
    assert la == [b.locate(i) for i in reversed(range(len(b)))][::-1]  # order of access plays no part
    assert la != [c.locate(i) for i in range(len(c))]
    big_h, big_w = a.sensor_sizes[0]
    for _, start, (x0, y0) in la:
        assert 0 <= x0 <= big_w - CROP[1] and 0 <= y0 <= big_h - CROP[0]
        assert start + N <= MvsecData(sim_file).num_events
    a.set_epoch(1)
    assert [a.locate(i) for i in range(len(a))] != la
    torch.testing.assert_close(b[1]["volume"], b[1]["volume"])


def test_collate_and_loss(sim_file):
    ds = EventWindowDataset(sim_file, num_events=N, crop=(32, 48), num_bins=3, seed=0)
    batch = collate_event_windows([ds[0], ds[1], ds[3]])
    sizes = [ds[i]["x"].shape[0] for i in (0, 1, 3)]
    assert batch["offsets"].tolist() == [0, sizes[0], sizes[0] + sizes[1], sum(sizes)]
    assert batch["volume"].shape == (3, 3, 32, 48)
    assert batch["x"].shape == (sum(sizes),) and batch["t0_s"].dtype == torch.float64
    flows = [torch.zeros(3, 2, 32 // s, 48 // s) for s in (2, 1)]
    out = flow_loss(flows, batch)
    assert torch.isfinite(out["loss"])
    # one training step of a tiny network on the batch: finite loss, a gradient on every weight
    net = FlowNet(3, base_channels=4, seed=0)
    loss = flow_loss(net(batch["volume"]), batch)["loss"]
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())


class _NumbaInWorker:
    """Collate that runs a parallel numba kernel in the worker process before collating."""

    def __init__(self, events):
        self.events = events

    def __call__(self, samples):
        cmax_volume(self.events, 3, num_threads=2)
        return collate_event_windows(samples)


def test_dataloader_workers_survive_numba(sim_file):
    ds = EventWindowDataset(sim_file, num_events=N, crop=CROP, num_bins=3, seed=0)
    events = MvsecData(sim_file).events(0, N)
    cmax_volume(events, 3, num_threads=2)  # numba's parallel layer started in the parent first
    _ = ds[0]  # and the parent has its own reader open before the fork
    loader = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=_NumbaInWorker(events))
    batches = list(loader)
    assert sum(b["volume"].shape[0] for b in batches) == len(ds)
    direct = collate_event_windows([ds[0], ds[1]])
    torch.testing.assert_close(batches[0]["volume"], direct["volume"])
    torch.testing.assert_close(batches[0]["offsets"], direct["offsets"])


def test_bad_input(sim_file, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        EventWindowDataset(tmp_path / "missing_data.hdf5", num_events=N, crop=CROP)
    n = MvsecData(sim_file).num_events
    with pytest.raises(ValueError, match="fewer than one sample"):
        EventWindowDataset(sim_file, num_events=n + 1, crop=CROP)
    with pytest.raises(ValueError, match="larger than the sensor"):
        EventWindowDataset(sim_file, num_events=N, crop=(256, 256))
    ds = EventWindowDataset(sim_file, num_events=N, crop=CROP)
    with pytest.raises(IndexError, match="out of range"):
        ds[len(ds)]
    # a window whose events all share one time stamp
    ev = np.zeros((10, 4))
    ev[:, 0], ev[:, 1], ev[:, 2], ev[:, 3] = np.arange(10), 1, 5.0, 1
    path = write_mvsec_data(tmp_path / "flat_data.hdf5", {"left": {"events": ev, "sensor_size": (4, 16)}})
    flat = EventWindowDataset(path, num_events=5, crop=(4, 16))
    with pytest.raises(ValueError, match="zero time"):
        flat[0]


def test_random_flags_must_be_bools(sim_file):
    """bool() took the text "no" as True (a random crop / start / flip where none was asked for) and 1 as a flag."""
    for name in ("random_crop", "random_start", "random_flip"):
        for bad in ("no", "False", 1, None):
            with pytest.raises(ValueError, match=f"{name} must be True or False, got {bad!r}"):
                EventWindowDataset(sim_file, num_events=N, crop=CROP, **{name: bad})
    ds = EventWindowDataset(sim_file, num_events=N, crop=CROP, random_crop=np.bool_(True), random_flip=False)
    assert (ds.random_crop, ds.random_start, ds.random_flip) == (True, False, False)
    assert type(ds.random_crop) is bool


def test_random_flip_mirrors_events_and_is_seeded(sim_file):
    plain = EventWindowDataset(sim_file, num_events=N, crop=CROP, num_bins=5, seed=4)
    flipped = EventWindowDataset(sim_file, num_events=N, crop=CROP, num_bins=5, seed=4, random_flip=True)
    seen = set()
    for i in range(len(plain)):
        a, b = plain[i], flipped[i]
        fx, fy = flipped.flips(i)
        seen.add((fx, fy))
        assert b["flipped"].tolist() == [fx, fy]
        want_x = (CROP[1] - 1) - a["x"] if fx else a["x"]
        want_y = (CROP[0] - 1) - a["y"] if fy else a["y"]
        assert torch.equal(b["x"], want_x) and torch.equal(b["y"], want_y) and torch.equal(b["tau"], a["tau"])
        vol = a["volume"].flip(-1) if fx else a["volume"]
        vol = vol.flip(-2) if fy else vol
        torch.testing.assert_close(b["volume"], vol)
        assert flipped.flips(i) == (fx, fy)  # the same draw every time
    assert len(seen) > 1
    # a negative index is the sample counted from the end, flips and all (numpy refused the negative seed)
    last, again = flipped[len(flipped) - 1], flipped[-1]
    assert flipped.flips(-1) == flipped.flips(len(flipped) - 1)
    for key in ("x", "y", "volume", "flipped"):
        assert torch.equal(again[key], last[key])


def test_teacher_flow_is_read_from_a_solved_file(sim_file, tmp_path):
    """A teacher file made by cmax solve is read into the samples (crop and flips applied), batched, and checked
    against the data's windows. The solver's flow of this file is zero in every window, so the crop and the flips
    are checked on a known field by test_teacher_flow_of_known_values_follows_crop_and_flips."""
    from cmax.result_file import read_window_flow
    from scripts.cli import main

    teacher = tmp_path / "teacher.h5"
    assert main(["solve", str(sim_file), "--window-events", str(N), "--out", str(teacher), "--no-progress"]) == 0
    ds = EventWindowDataset(sim_file, num_events=N, crop=CROP, num_bins=5, seed=1, random_flip=True,
                            random_crop=True, teacher_files=[teacher])
    for i in range(len(ds)):
        s = ds[i]
        x0, y0 = s["crop_origin"].tolist()
        want = read_window_flow(teacher, i)[:, y0:y0 + CROP[0], x0:x0 + CROP[1]] * (s["t1_s"] - s["t0_s"])
        fx, fy = ds.flips(i)
        if fx:
            want = want[:, :, ::-1] * np.array([-1, 1]).reshape(2, 1, 1)
        if fy:
            want = want[:, ::-1, :] * np.array([1, -1]).reshape(2, 1, 1)
        np.testing.assert_allclose(s["teacher"].numpy(), want, rtol=1e-6, atol=1e-6)
    batch = collate_event_windows([ds[0], ds[1]])
    assert batch["teacher"].shape == (2, 2, *CROP)
    with pytest.raises(ValueError, match="windows of num_events=1000"):
        EventWindowDataset(sim_file, num_events=1000, crop=CROP, teacher_files=[teacher])
    with pytest.raises(ValueError, match="1 teacher files for 2 data files"):
        EventWindowDataset([sim_file, sim_file], num_events=N, crop=CROP, teacher_files=[teacher])


def _edited_copy(src, dst, row: int, column: int, value):
    """A copy of the MVSEC file ``src`` with event ``row``'s ``column`` (x, y, t, p) set to ``value``."""
    import shutil

    import h5py

    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        ev = f["davis/left/events"]
        values = ev[row]
        values[column] = value
        ev[row] = values
    return dst


def test_events_that_are_wrong_throughout_a_file_are_named_as_it_is_opened(sim_file, tmp_path):
    """A NaN time or a coordinate outside the sensor was found only as its window was drawn, after a run had
    begun writing: a file's evenly spaced rows (its first and last among them) are checked as it is opened."""
    from cmax.mvsec import MvsecFormatError
    from learned.dataset import SAMPLE_CHECK_EVENTS, check_event_sample

    n = MvsecData(sim_file).num_events
    last = n - 1
    middle = int(np.linspace(0, last, SAMPLE_CHECK_EVENTS).round()[SAMPLE_CHECK_EVENTS // 2])
    for name, row, column, value, why in (
            ("nan", 0, 2, np.nan, r"rows \[0, 1\): field 't' holds 1 NaN/inf value\(s\)"),
            ("x", last, 0, 1e6, rf"rows \[{last}, {n}\): coordinates outside the sensor .*x in \[1000000.0, "),
            ("back", middle, 2, 0.0, rf"not sorted by time: t\[\d+\] = .* > t\[{middle}\] = 0.0"),
            ("pol", middle, 3, 0.5, rf"rows \[{middle}, {middle + 1}\): polarity")):
        bad = _edited_copy(sim_file, tmp_path / f"{name}_data.hdf5", row, column, value)
        with pytest.raises(MvsecFormatError, match=rf"{name}_data.hdf5: davis/left/events: {why}"):
            EventWindowDataset(bad, num_events=N, crop=CROP, num_bins=5)
    with MvsecData(sim_file) as data:  # (an intact file passes; a file with fewer rows than the sample too)
        check_event_sample(data)
        check_event_sample(data, count=10 ** 6)


def test_sizes_are_integers_not_truncated(sim_file):
    """int() took 2.5 events as 2, a crop of 64.7 rows as 64, num_bins 9.5 as 9, and the text "600" as 600."""
    for bad in (2000.5, "2000", True, 1, float("nan")):
        with pytest.raises(ValueError, match=f"num_events must be an integer >= 2, got {bad!r}"):
            EventWindowDataset(sim_file, num_events=bad, crop=CROP)
    for bad in ((64.7, 96), ("64", 96), (64,), 64, (0, 96), (True, 96)):
        with pytest.raises(ValueError, match=r"crop must be \(H, W\), two integers >= 1, got "):
            EventWindowDataset(sim_file, num_events=N, crop=bad)
    for bad in (9.5, "9", 1, False):
        with pytest.raises(ValueError, match=f"num_bins must be an integer >= 2, got {bad!r}"):
            EventWindowDataset(sim_file, num_events=N, crop=CROP, num_bins=bad)
    ds = EventWindowDataset(sim_file, num_events=np.int64(N), crop=[np.int64(64), 96], num_bins=np.int32(5))
    assert (ds.num_events, ds.crop, ds.num_bins) == (N, CROP, 5)


def test_a_dsec_event_file_gives_the_samples_of_the_same_events(sim_file, tmp_path):
    """A DSEC ``events.h5`` (``cmax convert --to dsec``) samples as the MVSEC file of the same events (their times
    rounded to DSEC's microseconds), on the file's own sensor size (the simulator's: the sensor_size attribute cmax
    convert writes, not DSEC's 480 x 640); one training step on it runs and writes its checkpoint."""
    import cmax.dsec as dsec
    from eval.export import export_dsec
    from learned.dataset import open_event_file
    from learned.train import TrainConfig, load_checkpoint, train

    with MvsecData(sim_file) as data:
        size = data.sensor_size
    assert tuple(size) != dsec.DSEC_SENSOR_SIZE
    h5 = export_dsec(sim_file, tmp_path / "events.h5")
    assert isinstance(open_event_file(h5), dsec.DsecEvents) and isinstance(open_event_file(sim_file), MvsecData)
    a = EventWindowDataset(sim_file, num_events=N, crop=CROP, num_bins=5, seed=3, random_crop=True, random_flip=True)
    b = EventWindowDataset(h5, num_events=N, crop=CROP, num_bins=5, seed=3, random_crop=True, random_flip=True)
    assert len(a) == len(b) > 2 and b.sensor_sizes == [tuple(size)]
    for i in range(len(a)):
        sa, sb = a[i], b[i]
        for key in ("x", "y", "pol", "p", "crop_origin", "flipped"):
            torch.testing.assert_close(sb[key], sa[key], rtol=0, atol=0)
        assert sb["t0_s"] == pytest.approx(sa["t0_s"], abs=0.6e-6)
        torch.testing.assert_close(sb["tau"], sa["tau"], rtol=0, atol=1e-3)
        torch.testing.assert_close(sb["volume"], sa["volume"], rtol=0, atol=5e-3)
    cfg = TrainConfig(num_events=N, crop=CROP, num_bins=5, batch_size=2, steps=1, checkpoint_every=1, seed=1)
    train(cfg, h5, tmp_path / "run", progress=False)
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 1


def test_teacher_flow_of_known_values_follows_crop_and_flips(sim_file, tmp_path, monkeypatch):
    """The solver's flow of the simulated rotation is zero in every window (and seed 1 flips no sample in x),
    so the test above cannot see a crop or a flip of it: here the teacher read is a known field, distinct per
    pixel and component, and seeds are taken that flip samples in x and in y (mutant: the mirrored dx kept
    its sign)."""
    import learned.dataset as dataset_module
    from scripts.cli import main

    teacher = tmp_path / "teacher.h5"
    assert main(["solve", str(sim_file), "--window-events", str(N), "--out", str(teacher), "--no-progress"]) == 0
    big_h, big_w = MvsecData(sim_file).sensor_size

    def field(path, k):  # px per second, a different value at every pixel, component and window
        yy, xx = np.mgrid[0:big_h, 0:big_w].astype(np.float32)
        return np.stack([xx + 0.01 * yy + k, -(yy + 0.02 * xx) - 2 * k])

    monkeypatch.setattr(dataset_module, "read_window_flow", field)
    seen = set()
    for seed in range(20):
        ds = EventWindowDataset(sim_file, num_events=N, crop=CROP, num_bins=5, seed=seed, random_flip=True,
                                random_crop=True, teacher_files=[teacher])
        for i in range(len(ds)):
            s = ds[i]
            x0, y0 = s["crop_origin"].tolist()
            fx, fy = ds.flips(i)
            seen.add((fx, fy))
            want = field(None, i)[:, y0:y0 + CROP[0], x0:x0 + CROP[1]] * (s["t1_s"] - s["t0_s"])
            if fx:  # the crop mirrored left-right: the flow at column w - 1 - c, its dx negated
                want = np.stack([-want[0][:, ::-1], want[1][:, ::-1]])
            if fy:
                want = np.stack([want[0][::-1], -want[1][::-1]])
            np.testing.assert_allclose(s["teacher"].numpy(), want, rtol=1e-6, atol=1e-6)
        if len(seen) == 4:
            break
    assert seen == {(False, False), (True, False), (False, True), (True, True)}
