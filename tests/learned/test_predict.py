"""learned.predict: the result file of a (tiny, barely trained) network, its units, crop and evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cmax.mvsec import MvsecData
from cmax.result_file import read_result
from eval.evaluate import evaluate_flow
from eval.simulator import simulate
from learned.predict import predict
from learned.train import CheckpointError, TrainConfig, load_checkpoint, model_from_checkpoint, train
from learned.volume import event_volume

CFG = TrainConfig(num_events=600, crop=(32, 64), num_bins=5, batch_size=2, steps=1, checkpoint_every=1, seed=1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    paths = simulate("indoor_flying", out, duration_s=0.2, seed=0, progress=False, camera_scale=0.25)
    run = tmp_path_factory.mktemp("run")
    train(CFG, paths["data"], run, progress=False)
    return paths, run / "checkpoint.pt"


def test_result_file_shape_crop_and_units(setup, tmp_path):
    paths, ckpt_path = setup
    out = predict(ckpt_path, paths["data"], 1, tmp_path / "pred.h5", progress=False)
    r = read_result(out)
    data = MvsecData(paths["data"])
    windows = data.frame_windows(1)
    big_h, big_w = data.sensor_size
    assert len(r) == len(windows) and r.flow_px_per_s.shape == (len(windows), 2, big_h, big_w)
    assert all(s == "ok" for s in r.status)
    assert r.attrs["dt_frames"] == 1 and r.attrs["method"] == "learned_flow"
    x0, y0, w, h = r.attrs["flow_region"]
    assert (w, h) == (64, 32) and (x0, y0) == ((big_w - 64) // 2, (big_h - 32) // 2)
    inside = np.zeros((big_h, big_w), dtype=bool)
    inside[y0:y0 + h, x0:x0 + w] = True
    assert np.all(r.flow_px_per_s[:, :, ~inside] == 0) and np.any(r.flow_px_per_s[:, :, inside] != 0)
    np.testing.assert_array_equal(r.event_i0, [w_[2] for w_ in windows])
    # window 0 by hand: the 600 events centred on the window, px per bin -> px/s
    t0, t1, _, _ = windows[0]
    c = data.search_time(0.5 * (t0 + t1))
    i0 = min(max(c - 300, 0), data.num_events - 600)
    ev = data.events(i0, i0 + 600)
    tn0, tn1 = float(ev.t[0]), float(ev.t[-1])
    assert (r.extras["input_t0_s"][0], r.extras["input_t1_s"][0]) == (tn0, tn1)
    xs, ys = ev.x.astype(np.float32) - x0, ev.y.astype(np.float32) - y0
    keep = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
    vol = event_volume(torch.from_numpy(xs[keep]), torch.from_numpy(ys[keep]), torch.from_numpy(ev.t[keep].copy()),
                       torch.from_numpy(ev.p[keep].copy()), 5, h, w, t0_s=tn0, t1_s=tn1)
    model = model_from_checkpoint(load_checkpoint(ckpt_path)).eval()
    with torch.no_grad():
        uv = model(vol[None])[-1][0].double().numpy()
    np.testing.assert_allclose(r.flow_px_per_s[0][:, y0:y0 + h, x0:x0 + w], uv * 4 / (tn1 - tn0), rtol=1e-5)


def test_full_sensor_dt4_and_evaluate_scores_it(setup, tmp_path):
    paths, ckpt_path = setup
    out = predict(ckpt_path, paths["data"], 4, tmp_path / "pred4.h5", region="full", num_events=500,
                  progress=False)
    r = read_result(out)
    assert len(r) == len(MvsecData(paths["data"]).frame_windows(4))
    assert r.attrs["network_input_size"] == [80, 96] and r.attrs["flow_region"] == [0, 0, 86, 65]
    assert set(r.extras["input_num_events"].tolist()) == {500}
    assert np.count_nonzero(r.flow_px_per_s[0, 0]) > 0.9 * r.flow_px_per_s[0, 0].size
    m = evaluate_flow(paths["data"], paths["gt"], out, 4, "standard", tmp_path / "eval", progress=False,
                      section="all", figures=0)
    assert math.isfinite(m["sequence_metrics"]["aee"]) and m["sequence_metrics"]["n_windows"] == len(r)


def test_bad_checkpoints_and_arguments(setup, tmp_path):
    paths, ckpt_path = setup
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00" * 10)
    with pytest.raises(CheckpointError, match="junk.pt: not a torch checkpoint"):
        predict(junk, paths["data"], 1, tmp_path / "p.h5", progress=False)
    ckpt = load_checkpoint(ckpt_path)
    ckpt["arch"] = {**ckpt["arch"], "base_channels": 32}
    torch.save(ckpt, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="do not fit the architecture"):
        predict(tmp_path / "other.pt", paths["data"], 1, tmp_path / "p.h5", progress=False)
    big = load_checkpoint(ckpt_path)
    big["config"] = {**big["config"], "crop": [64, 96]}
    torch.save(big, tmp_path / "big.pt")
    with pytest.raises(ValueError, match="larger than the sensor"):
        predict(tmp_path / "big.pt", paths["data"], 1, tmp_path / "p.h5", progress=False)
    with pytest.raises(ValueError, match="region"):
        predict(ckpt_path, paths["data"], 1, tmp_path / "p.h5", region="middle", progress=False)
    assert not (tmp_path / "p.h5").exists()


def test_an_interrupted_prediction_resumes_to_the_same_file(setup, tmp_path, monkeypatch, capsys):
    import learned.predict as lp
    from cmax.driver import parts_dir_for
    from scripts.cli import main

    paths, ckpt_path = setup
    whole = predict(ckpt_path, paths["data"], 1, tmp_path / "whole.h5", progress=False)
    out = tmp_path / "pred.h5"
    calls = []
    real = lp.window_input

    def stop_at_window_3(data, t0, t1, count):
        calls.append(t0)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(data, t0, t1, count)

    monkeypatch.setattr(lp, "window_input", stop_at_window_3)
    with pytest.raises(KeyboardInterrupt):
        predict(ckpt_path, paths["data"], 1, out, progress=False)
    assert not out.exists() and len(list(parts_dir_for(out).glob("*.npz"))) == 3  # windows 0-2 kept
    args = ["predict", "--checkpoint", str(ckpt_path), "--data", str(paths["data"]), "--dt", "1", "--out", str(out),
            "--no-progress"]
    assert main(args) == 2  # neither --resume nor --overwrite: the parts are named
    assert f"{parts_dir_for(out)} exists" in capsys.readouterr().err
    # another setting: refused, naming it
    with pytest.raises(ValueError, match=r"parts made with other windows or settings .*input_num_events.*"
                                         r"cmax predict --overwrite"):
        predict(ckpt_path, paths["data"], 1, out, num_events=500, resume=True, progress=False)
    calls.clear()
    monkeypatch.setattr(lp, "window_input", lambda *a: (calls.append(a[1]), real(*a))[1])
    assert main([*args, "--resume"]) == 0
    n = len(MvsecData(paths["data"]).frame_windows(1))
    assert len(calls) == n - 3 and not parts_dir_for(out).exists()  # only the missing windows computed
    a, b = read_result(whole), read_result(out)
    np.testing.assert_array_equal(a.flow_px_per_s, b.flow_px_per_s)
    assert a.status == b.status and a.attrs == b.attrs
    assert {key: str(v.dtype) for key, v in b.extras.items()} == {
        "input_t0_s": "float64", "input_t1_s": "float64", "input_num_events": "int64"}
    for key in a.extras:
        np.testing.assert_array_equal(a.extras[key], b.extras[key])
    calls.clear()
    assert main([*args, "--resume"]) == 0 and calls == []  # finished: kept as it is
    assert main(args) == 2 and "--overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0 and len(calls) == n


def test_a_resume_with_another_checkpoint_at_the_same_path_is_refused(setup, tmp_path):
    import shutil

    paths, ckpt_path = setup
    ckpt = tmp_path / "checkpoint.pt"
    shutil.copy(ckpt_path, ckpt)
    out = predict(ckpt, paths["data"], 4, tmp_path / "p.h5", progress=False)
    assert read_result(out, load_flow=False).attrs["checkpoint_step"] == 1
    state = torch.load(ckpt, weights_only=False)
    name = next(iter(state["model"]))
    state["model"][name] = state["model"][name] + 1.0  # other weights, same step and path
    torch.save(state, ckpt)
    with pytest.raises(ValueError, match=r"other windows or settings \(differences: attrs\.checkpoint_sha256\)"):
        predict(ckpt, paths["data"], 4, out, progress=False, resume=True)


def test_the_recorded_hash_is_of_the_bytes_the_weights_came_from(setup, tmp_path, monkeypatch):
    """The hash was taken from the file after it was loaded: a training run that replaced the checkpoint in
    between (atomically, as it writes them) left a hash that described other weights than those used."""
    import hashlib
    import shutil

    import learned.predict as lp

    paths, ckpt_path = setup
    ckpt = tmp_path / "checkpoint.pt"
    shutil.copy(ckpt_path, ckpt)
    used = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    real = lp.model_from_checkpoint

    def then_a_new_checkpoint(state, path, *args, **kwargs):
        model = real(state, path, *args, **kwargs)
        newer = {**state, "step": state["step"] + 1,
                 "model": {k: v + 1.0 if v.is_floating_point() else v for k, v in state["model"].items()}}
        torch.save(newer, tmp_path / "newer.pt")
        (tmp_path / "newer.pt").replace(ckpt)  # as the trainer's atomic write
        return model

    monkeypatch.setattr(lp, "model_from_checkpoint", then_a_new_checkpoint)
    attrs = read_result(predict(ckpt, paths["data"], 4, tmp_path / "p.h5", progress=False), load_flow=False).attrs
    assert hashlib.sha256(ckpt.read_bytes()).hexdigest() != used  # the file did change under the prediction
    assert attrs["checkpoint_sha256"] == used and attrs["checkpoint_step"] == 1


def test_kept_checkpoint_beats_zero_flow_on_a_held_out_sequence(tmp_path):
    """The committed flow network (learned/checkpoints/flownet_quarter_sim.pt) learned motion: on a short
    simulated sequence it never saw (half scale, seed 11, dt = 4, the whole sensor) its AEE is well below
    zero flow's (measured 1.31 against 4.79 px)."""
    from pathlib import Path

    import learned
    from scripts.demo import _zero_result

    ckpt = Path(learned.__file__).resolve().parent / "checkpoints" / "flownet_quarter_sim.pt"
    sim = simulate("indoor_flying", tmp_path / "sim", duration_s=0.4, seed=11, progress=False, camera_scale=0.5)
    net = predict(ckpt, sim["data"], 4, tmp_path / "net.h5", region="full", progress=False)
    zero = _zero_result(net, tmp_path / "zero.h5")
    aee = {name: evaluate_flow(sim["data"], sim["gt"], pred, 4, out_dir=tmp_path / name, progress=False,
                               section="all", figures=0)["sequence_metrics"]["aee"]
           for name, pred in (("net", net), ("zero", zero))}
    assert aee["net"] < 0.5 * aee["zero"]


def test_cli_predict_frame_step(setup, tmp_path, capsys):
    """``cmax predict --frame-step S``: the windows of frames 0, S, 2S, ..., each the same as in the full run."""
    from scripts.cli import main

    paths, ckpt = setup
    runs = {}
    for step in (1, 2):
        out = tmp_path / f"s{step}.h5"
        assert main(["predict", "--checkpoint", str(ckpt), "--data", str(paths["data"]), "--dt", "1", "--out", str(out),
                     "--frame-step", str(step), "--no-progress"]) == 0
        runs[step] = read_result(out)
    every, half = runs[1], runs[2]
    assert len(half) == (len(every) + 1) // 2
    np.testing.assert_array_equal(half.t0_s, every.t0_s[::2])
    np.testing.assert_array_equal(half.flow_px_per_s, every.flow_px_per_s[::2])
    capsys.readouterr()
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(paths["data"]), "--dt", "1", "--out",
                 str(tmp_path / "bad.h5"), "--frame-step", "0", "--no-progress"]) == 2
    assert "--frame-step must be >= 1, got 0" in capsys.readouterr().err
    # beyond the result file's 64-bit attributes: named, not h5py's traceback (object dtype) after the windows ran
    for option in ("--frame-step", "--num-events"):
        assert main(["predict", "--checkpoint", str(ckpt), "--data", str(paths["data"]), "--dt", "1", "--out",
                     str(tmp_path / "big.h5"), option, str(10 ** 20), "--no-progress"]) == 2
        assert f"{option} {10 ** 20}: must be below 2**63" in capsys.readouterr().err
        assert not (tmp_path / "big.h5").exists()


def test_counts_of_the_predictors_are_checked_not_truncated(tmp_path):
    from learned.predict import check_predict_args, input_count

    data, out = tmp_path / "d.hdf5", tmp_path / "p.h5"
    assert check_predict_args("crop", 4, out, data, 2)[0] == 4
    assert check_predict_args("crop", 4.0, out, data)[0] == 4  # (a whole number of frames serves)
    # (NaN and inf were int()'s raw ValueError / OverflowError)
    for bad in (0, 2.5, float("nan"), float("inf"), True, "4"):
        with pytest.raises(ValueError, match=f"dt must be a positive number of frames, got {bad!r}"):
            check_predict_args("crop", bad, out, data)
    # (2.5 was truncated to 2 by the frame windows: every second frame, unsaid)
    for bad in (0, 2.5, True, "2", None):
        with pytest.raises(ValueError, match=f"frame_step must be an integer >= 1 \\(frames\\), got {bad!r}"):
            check_predict_args("crop", 1, out, data, bad)
    # (int() truncated 2.5 to 2 and read "600" as 600)
    assert input_count({"num_events": 600}, None) == 600 and input_count({"num_events": 600}, np.int64(50)) == 50
    for bad in (2.5, "600", True, 1, float("nan")):
        with pytest.raises(ValueError, match=f"num_events must be an integer >= 2, got {bad!r}"):
            input_count({"num_events": 600}, bad)
    with pytest.raises(ValueError, match="num_events must be an integer >= 2, got 600.5"):
        input_count({"num_events": 600.5}, None)


def test_an_event_file_with_listed_windows_predicts_as_the_mvsec_file(setup, tmp_path, capsys):
    """``cmax predict --data EVENTS.npz --windows TIMESTAMPS``: on the same events as the MVSEC file and its frame
    windows (to the microsecond), the same network inputs and flows; on DSEC's layout with its rectify map too,
    scored by ``cmax evaluate-dsec-flow``."""
    from scripts.cli import main

    paths, ckpt_path = setup
    whole = read_result(predict(ckpt_path, paths["data"], 1, tmp_path / "mvsec.h5", progress=False))
    with MvsecData(paths["data"]) as data:
        ev = data.events(0, data.num_events)
        size = data.sensor_size
    npz = tmp_path / "events.npz"
    np.savez(npz, t=ev.t, x=ev.x, y=ev.y, p=ev.p, sensor_size=np.array(size))
    stamps = tmp_path / "windows.txt"
    stamps.write_text("".join(f"{round(a * 1e6)}, {round(b * 1e6)}\n" for a, b in zip(whole.t0_s, whole.t1_s,
                                                                                      strict=True)))
    out = tmp_path / "events.h5"
    assert main(["predict", "--checkpoint", str(ckpt_path), "--data", str(npz), "--windows", str(stamps), "--out",
                 str(out), "--no-progress"]) == 0, capsys.readouterr().err
    r = read_result(out)
    assert len(r) == len(whole) and r.attrs["windowing"] == "list" and r.attrs["input_format"] == "npz"
    np.testing.assert_array_equal(r.extras["input_t0_s"], whole.extras["input_t0_s"])
    np.testing.assert_array_equal(r.extras["input_num_events"], whole.extras["input_num_events"])
    np.testing.assert_allclose(r.flow_px_per_s, whole.flow_px_per_s, rtol=1e-6, atol=1e-4)
    assert r.attrs["flow_region"] == whole.attrs["flow_region"]
    # DSEC's layout: the network on the rectified events, scored on the flow GT written beside them
    d = tmp_path / "dsec"
    assert main(["convert", str(paths["data"]), "--to", "dsec", "--out", str(d), "--gt", str(paths["gt"]),
                 "--calib", str(paths["calib_dir"])]) == 0
    with pytest.warns(UserWarning, match="the network was trained on raw .unrectified. events and is fed "
                                         "rectified ones here"):
        rc = main(["predict", "--checkpoint", str(ckpt_path), "--data", str(d / "events.h5"), "--windows",
                   str(d / "flow" / "forward_timestamps.txt"), "--rectify-map", str(d / "rectify_map.h5"),
                   "--sensor-size", *map(str, size), "--full-sensor", "--out", str(tmp_path / "d.h5"),
                   "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    rd = read_result(tmp_path / "d.h5", load_flow=False)
    assert rd.attrs["flow_grid"] == "rectified" and rd.attrs["input_format"] == "dsec"
    # a map that sends every event beyond the image: each window flagged, its input the events the map kept
    import h5py

    with h5py.File(d / "rectify_map.h5", "r+") as f:
        f["rectify_map"][...] = -100.0
    with pytest.warns(UserWarning, match="trained on raw"):
        assert main(["predict", "--checkpoint", str(ckpt_path), "--data", str(d / "events.h5"), "--windows",
                     str(d / "flow" / "forward_timestamps.txt"), "--rectify-map", str(d / "rectify_map.h5"),
                     "--sensor-size", *map(str, size), "--out", str(tmp_path / "gone.h5"), "--no-progress"]) == 0
    gone = read_result(tmp_path / "gone.h5", load_flow=False)
    assert set(gone.status) == {"too_few_events"} and not np.any(gone.extras["input_num_events"])
    assert main(["evaluate-dsec-flow", "--pred", str(tmp_path / "d.h5"), "--gt", str(d / "flow")]) == 0
    assert f"{len(rd)} of {len(rd)} GT windows scored" in capsys.readouterr().out
    # the options of the two inputs kept apart
    for argv, message in (([str(npz), "--dt", "1", "--windows", str(stamps)], "--dt applies to an MVSEC file"),
                          ([str(npz)], "give its windows, --windows TIMESTAMPS"),
                          ([str(npz), "--windows", str(stamps), "--model", "egodepth"], "--model egodepth reads"),
                          ([str(paths["data"]), "--windows", str(stamps)], "--windows applies to an event file"),
                          ([str(paths["data"])], "give --dt 1|4")):
        rc = main(["predict", "--checkpoint", str(ckpt_path), "--data", *argv, "--out", str(tmp_path / "x.h5"),
                   "--no-progress"])
        assert rc == 2 and message in capsys.readouterr().err, argv


class _Events:
    """Events of given arrays (``t``, ``x``, ``y``, ``p``); ``keep(mask)``: those where ``mask`` holds."""

    def __init__(self, t, x, y, p):
        self.t, self.x, self.y, self.p = t, x, y, p

    def __len__(self):
        return len(self.t)

    def keep(self, mask):
        return _Events(self.t[mask], self.x[mask], self.y[mask], self.p[mask])


class _Source:
    """An event source of given arrays (``num_events``, ``events(i0, i1)``, ``sensor_size``), no search of its own."""

    def __init__(self, t, x=None, y=None, p=None, sensor_size=(4, 6)):
        n = len(t)
        zeros, ones = np.zeros(n, np.float32), np.ones(n, np.float32)
        self._ev = _Events(np.asarray(t, np.float64), zeros if x is None else np.asarray(x, np.float32),
                           zeros if y is None else np.asarray(y, np.float32),
                           ones if p is None else np.asarray(p, np.float32))
        self.num_events, self.sensor_size = n, sensor_size

    def events(self, i0, i1):
        return self._ev.keep(slice(i0, i1))


def test_input_range_centres_count_events_on_the_centre_and_stays_inside_the_file():
    """The ``count`` events are ``[centre - count // 2, centre + count - count // 2)``, shifted to stay in ``[0, n)``;
    all of them where the file holds ``count`` or fewer."""
    from learned.predict import _input_range

    assert _input_range(10, 5, 4) == (3, 7)
    assert _input_range(10, 5, 3) == (4, 7)
    assert _input_range(10, 1, 4) == (0, 4)
    assert _input_range(10, 9, 4) == (6, 10)
    assert _input_range(10, 5, 10) == (0, 10) and _input_range(3, 1, 10) == (0, 3)


def test_a_window_with_one_input_event_is_too_few_events():
    """Under 2 events in the input (the file holding one; a rectification keeping one of several): too_few_events
    with no events, not a zero_duration of the one event."""
    from learned.predict import network_input, window_input

    assert window_input(_Source([0.5]), 0.0, 1.0, 4, centre=0)[:2] == ("too_few_events", None)
    status, ev, extras = window_input(_Source([0.5, 0.5]), 0.0, 1.0, 4, centre=0)
    assert status == "zero_duration" and len(ev) == 2
    src = _Source([0.1, 0.2, 0.3, 0.4])
    status, ev, extras = network_input(src, 0.0, 1.0, 4, centre=2, transform=lambda e: e.keep(e.t < 0.15))
    assert (status, ev, extras["input_num_events"]) == ("too_few_events", None, 1)
    assert math.isnan(extras["input_t0_s"])
    status, ev, extras = network_input(src, 0.0, 1.0, 4, centre=2, transform=lambda e: e.keep(e.t < 0.25))
    assert status == "ok" and (extras["input_t0_s"], extras["input_t1_s"], extras["input_num_events"]) == (0.1, 0.2, 2)


def test_flow_records_drop_input_events_off_the_crop_and_convert_to_px_per_s():
    """The network sees the events inside its crop only (a rectified event at x0 + cw - 0.5 is beyond its last
    column, though half of it would land there), and its px per bin are (B - 1) / (t_N - t_0) px/s, placed at the
    crop's corner."""
    from learned.predict import _flow_records, _Region

    seen = []

    def model(vol):
        seen.append(vol)
        return [torch.ones((1, 2) + vol.shape[2:], dtype=torch.float32)]

    r = _Region(4, 6, 2, 1, 2, 3, 2, 3)  # (sensor 4 x 6, the 2 x 3 crop at x0 = 2, y0 = 1)
    src = _Source([1.0, 1.1, 1.2, 1.5], x=[2.0, 3.0, 4.5, 4.0], y=[1.0, 2.0, 1.0, 2.0])
    window = type("W", (), {"t0_s": 0.9, "t1_s": 1.6, "e0": 0, "e1": 4})  # (the input spans 1.0 to 1.5 s)
    rec = _flow_records(model, src, 4, r, 3, "cpu", centres=[2])(0, window)
    vol = seen[0][0]
    assert vol.shape == (3, 2, 3)
    assert float(vol[:, :, 2].abs().sum()) == 1.0  # (the event at x = 4 only, x = 4.5 dropped)
    assert float(vol.abs().sum()) == 3.0
    want = np.zeros((2, 4, 6))
    want[:, 1:3, 2:5] = 2 / 0.5
    np.testing.assert_allclose(rec.flow_px_per_s, want, rtol=1e-6)


def test_event_file_windows_centre_on_the_first_event_at_or_after_their_mid_time(monkeypatch):
    """``predict_events`` on a source that cannot search its times: each window's centre is the first event at or
    after its mid time (``MvsecData.search_time``'s), also where an event lies exactly at the mid time."""
    import learned.predict as lp

    got = {}
    monkeypatch.setattr(lp, "read_checkpoint", lambda path: ({"config": {"num_events": 2, "crop": [2, 2]},
                                                               "arch": {"num_bins": 3}, "step": 1}, "0" * 64))
    monkeypatch.setattr(lp, "model_from_checkpoint", lambda ckpt, path: torch.nn.Identity())
    monkeypatch.setattr(lp, "_flow_records", lambda *a: got.setdefault("centres", a[6]))
    monkeypatch.setattr(lp, "write_network_result", lambda *a: None)
    src = _Source([0.0, 0.25, 0.5, 0.75, 1.0])
    lp.predict_events("c.pt", src, [(0.0, 1.0, 0, 5), (0.4, 0.7, 2, 3), (0.7, 1.0, 3, 5)], "o.h5",
                      source_attrs={}, progress=False)
    assert got["centres"] == [2, 3, 4]
