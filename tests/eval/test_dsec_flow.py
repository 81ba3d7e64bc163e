"""``eval.dsec_flow``: DSEC's optical-flow PNGs, a result scored on them against a naive per-pixel reference, and
the submission folder."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from cmax.result_file import ResultWriter, WindowRecord
from eval.dsec_flow import (
    DsecFlowError,
    decode_flow_png,
    encode_flow_png,
    evaluate_dsec_flow,
    find_flow_gt,
    flow_errors,
    read_flow_png,
    write_flow_png,
    write_submission,
)
from eval.png16 import read_png

H, W = 6, 9
T0_US = 50_000_000_000  # (DSEC's clock: tens of thousands of seconds of microseconds)


def test_encoding_is_dsecs_and_round_trips_to_a_128th_of_a_pixel(tmp_path):
    rng = np.random.default_rng(0)
    flow = rng.uniform(-40, 40, (2, H, W))
    valid = rng.random((H, W)) > 0.3
    a = encode_flow_png(flow, valid)
    assert a.dtype == np.uint16 and a.shape == (H, W, 3)
    # channel by channel as the dataset's page gives it: x = (R - 2**15) / 128, y = (G - 2**15) / 128, B valid
    np.testing.assert_array_equal(a[..., 0], np.rint(flow[0] * 128) + 32768)
    np.testing.assert_array_equal(a[..., 1], np.rint(flow[1] * 128) + 32768)
    np.testing.assert_array_equal(a[..., 2], valid)
    path = write_flow_png(tmp_path / "000000.png", flow, valid)
    np.testing.assert_array_equal(read_png(path), a)
    got, got_valid = read_flow_png(path)
    assert got.shape == (2, H, W) and got.dtype == np.float32
    np.testing.assert_allclose(got, flow, rtol=0, atol=0.5 / 128 + 1e-6)
    np.testing.assert_array_equal(got_valid, valid)


def test_encoding_clips_and_marks_non_finite_pixels_invalid():
    flow = np.zeros((2, 2, 2))
    flow[0, 0, 0], flow[1, 1, 1], flow[0, 1, 0] = 300.0, -300.0, np.nan
    with pytest.warns(UserWarning, match="2 flow value"):
        a = encode_flow_png(flow)
    assert a[0, 0, 0] == 65535 and a[1, 1, 1] == 0
    assert a[1, 0, 2] == 0 and a[1, 0, 0] == 32768 and a[0, 0, 2] == 1
    with pytest.raises(DsecFlowError, match=r"\(2, H, W\)"):
        encode_flow_png(np.zeros((3, 2, 2)))
    with pytest.raises(DsecFlowError, match="16-bit RGB"):
        decode_flow_png(np.zeros((2, 2, 3), np.uint8))


def _naive(pred, gt, valid):
    ee, ae, over = [], [], {1: 0, 2: 0, 3: 0}
    for y in range(gt.shape[1]):
        for x in range(gt.shape[2]):
            if not valid[y, x]:
                continue
            u, v, ug, vg = pred[0, y, x], pred[1, y, x], gt[0, y, x], gt[1, y, x]
            e = math.sqrt((u - ug) ** 2 + (v - vg) ** 2)
            ee.append(e)
            c = (u * ug + v * vg + 1) / math.sqrt((u * u + v * v + 1) * (ug * ug + vg * vg + 1))
            ae.append(math.degrees(math.acos(max(-1.0, min(1.0, c)))))
            for t in over:
                over[t] += e > t
    return ee, ae, over


def test_flow_errors_against_a_naive_loop():
    rng = np.random.default_rng(1)
    gt = rng.uniform(-5, 5, (2, H, W))
    pred = gt + rng.normal(0, 2, (2, H, W))
    valid = rng.random((H, W)) > 0.2
    s = flow_errors(pred, gt, valid)
    ee, ae, over = _naive(pred, gt, valid)
    assert s["n"] == len(ee) == int(valid.sum())
    assert s["epe_sum"] == pytest.approx(sum(ee), rel=1e-12)
    assert s["ae_sum_deg"] == pytest.approx(sum(ae), rel=1e-10)
    assert (s["over_1"], s["over_2"], s["over_3"]) == (over[1], over[2], over[3])
    assert 0 < over[3] < over[1] < s["n"]  # (the thresholds are exercised)


def _gt_folder(tmp_path, flows, valids, spans):
    root = tmp_path / "flow"
    (root / "forward").mkdir(parents=True)
    for i, (f, v) in enumerate(zip(flows, valids, strict=True)):
        write_flow_png(root / "forward" / f"{2 * i:06d}.png", f, v)
    lines = ["# from_timestamp_us, to_timestamp_us"] + [f"{a}, {b}" for a, b in spans]
    (root / "forward_timestamps.txt").write_text("\n".join(lines) + "\n")
    return root


def _result(path, spans_us, flows_px_per_s, statuses=None, grid="rectified", more=None):
    attrs = {"method": "patch_flow", "flow_grid": grid} if grid else {"method": "patch_flow"}
    attrs.update(more or {})
    with ResultWriter(path, len(spans_us), (H, W), attrs, {}) as w:
        for k, ((a, b), f) in enumerate(zip(spans_us, flows_px_per_s, strict=True)):
            status = "ok" if statuses is None else statuses[k]
            w.write(k, WindowRecord(a * 1e-6, b * 1e-6, np.asarray(f, np.float32), 1.0, 0.5, 0.01, 3, 100, status))
    return path


def _case(tmp_path, seed=2):
    rng = np.random.default_rng(seed)
    spans = [(T0_US + 100_000 * i, T0_US + 100_000 * (i + 1) + 7_003 * i) for i in range(4)]  # (overlapping)
    gts = [rng.uniform(-8, 8, (2, H, W)) for _ in spans]
    valids = [rng.random((H, W)) > 0.25 for _ in spans]
    preds = [g + rng.normal(0, 1.5, (2, H, W)) for g in gts]  # displacements
    rates = [p / ((b - a) * 1e-6) for p, (a, b) in zip(preds, spans, strict=True)]
    return spans, gts, valids, preds, rates


def test_evaluate_against_the_naive_figures(tmp_path):
    spans, gts, valids, preds, rates = _case(tmp_path)
    gt = _gt_folder(tmp_path, gts, valids, spans)
    # the result: its windows in another order, one GT window missing, one window the GT does not have
    order = [2, 0, 1]
    pred = _result(tmp_path / "r.h5", [spans[i] for i in order] + [(1, 2)],
                   [rates[i] for i in order] + [np.zeros((2, H, W))])
    m = evaluate_dsec_flow(pred, gt, tmp_path / "m.json")
    assert m["n_gt_windows"] == 4 and m["n_scored"] == 3 and m["missing"] == ["000006.png"]
    ee_all, ae_all, per = [], [], []
    for i in range(3):
        q, _ = read_flow_png(gt / "forward" / f"{2 * i:06d}.png")  # (the GT as the PNG holds it)
        ee, ae, over = _naive(preds[i], q, valids[i])
        ee_all += ee
        ae_all += ae
        per.append((np.mean(ee), np.mean(ae), 100 * over[1] / len(ee)))
    assert m["pooled"]["epe_px"] == pytest.approx(np.mean(ee_all), rel=1e-5)
    assert m["pooled"]["ae_deg"] == pytest.approx(np.mean(ae_all), rel=1e-5)
    assert m["pooled"]["3pe_percent"] == pytest.approx(100 * np.mean(np.array(ee_all) > 3))
    assert m["window_mean"]["epe_px"] == pytest.approx(np.mean([p[0] for p in per]), rel=1e-5)
    assert m["window_mean"]["1pe_percent"] == pytest.approx(np.mean([p[2] for p in per]), rel=1e-9)
    assert [r["k"] for r in m["per_window"]] == [1, 2, 0]
    assert (tmp_path / "m.json").is_file()


def test_evaluate_draws_windows_spread_over_the_sequence(tmp_path):
    spans, gts, valids, preds, rates = _case(tmp_path, seed=5)
    gt = _gt_folder(tmp_path, gts, valids, spans)
    pred = _result(tmp_path / "r.h5", spans, rates)
    m = evaluate_dsec_flow(pred, gt, figures_dir=tmp_path / "figs", figure_count=2)
    assert [Path(f).name for f in m["figures"]] == ["window_00000.png", "window_00003.png"]
    assert all(read_png(f).shape[2] in (3, 4) for f in m["figures"])
    assert "figures" not in evaluate_dsec_flow(pred, gt, figures_dir=tmp_path / "none", figure_count=0)
    with pytest.raises(DsecFlowError, match="figure_count must be an integer >= 0"):
        evaluate_dsec_flow(pred, gt, figures_dir=tmp_path / "figs", figure_count=-1)


def test_evaluate_flagged_windows_and_refusals(tmp_path):
    spans, gts, valids, preds, rates = _case(tmp_path, seed=3)
    gt = _gt_folder(tmp_path, gts, valids, spans)
    pred = _result(tmp_path / "r.h5", spans, rates, ["ok", "too_few_events", "ok", "ok"])
    assert evaluate_dsec_flow(pred, gt)["n_scored"] == 4
    assert evaluate_dsec_flow(pred, gt / "forward", ok_only=True)["n_scored"] == 3  # (the forward folder too)
    other = _result(tmp_path / "o.h5", [(1, 2)], [rates[0]])
    with pytest.raises(DsecFlowError, match="have none of the GT's spans.*solve with --windows"):
        evaluate_dsec_flow(other, gt)
    raw = _result(tmp_path / "raw.h5", spans, rates, grid=None)
    with pytest.warns(UserWarning, match="not solved on the rectified grid"):
        evaluate_dsec_flow(raw, gt)
    (gt / "forward" / "000006.png").unlink()
    with pytest.raises(DsecFlowError, match="3 PNG.*lists 4 window"):
        find_flow_gt(gt)
    with pytest.raises(DsecFlowError, match="no forward_timestamps.txt"):
        find_flow_gt(tmp_path)


def test_submission_pngs_named_by_file_index(tmp_path):
    spans, gts, valids, preds, rates = _case(tmp_path, seed=4)
    pred = _result(tmp_path / "r.h5", spans, rates, ["ok", "ok", "no_motion", "ok"])
    csv = tmp_path / "seq.csv"
    csv.write_text("# from_timestamp_us, to_timestamp_us, file_index\n"
                   + "".join(f"{a}, {b}, {820 + 10 * i}\n" for i, (a, b) in enumerate(spans[:3])))
    done = write_submission(pred, csv, tmp_path / "sub")
    assert done["flagged"] == 1
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["000820.png", "000830.png", "000840.png"]
    for i in range(3):
        got, valid = read_flow_png(tmp_path / "sub" / f"{820 + 10 * i:06d}.png")
        np.testing.assert_allclose(got, preds[i], rtol=0, atol=0.5 / 128 + 1e-4)
        assert valid.all()
    csv.write_text(f"{spans[0][0]}, {spans[0][1]}, 1\n5, 6, 2\n")
    with pytest.raises(DsecFlowError, match="no window for 1 of the 2 lines .* line 2: 5 to 6 us"):
        write_submission(pred, csv, tmp_path / "sub2")
    assert not (tmp_path / "sub2").exists()  # (refused before anything is written)
    csv.write_text(f"{spans[0][0]}, {spans[0][1]}\n")
    with pytest.raises(DsecFlowError, match="no file_index column"):
        write_submission(pred, csv, tmp_path / "sub2")


def test_submission_refuses_a_repeated_file_index(tmp_path):
    """Two lines of one file_index would both be written to one PNG (the first lost): refused, naming both lines,
    before anything is written."""
    spans, gts, valids, preds, rates = _case(tmp_path, seed=5)
    pred = _result(tmp_path / "r.h5", spans, rates)
    csv = tmp_path / "seq.csv"
    csv.write_text("# from_timestamp_us, to_timestamp_us, file_index\n"
                   + "".join(f"{a}, {b}, {i}\n" for (a, b), i in zip(spans, [7, 9, 7, 11], strict=True)))
    with pytest.raises(DsecFlowError, match="seq.csv: line 4 repeats file_index 7 of line 2"):
        write_submission(pred, csv, tmp_path / "sub")
    assert not (tmp_path / "sub").exists()


def test_evaluate_refuses_a_non_finite_flow_on_a_gt_pixel(tmp_path):
    """A NaN in the result's flow where the GT has a pixel made EPE and AE NaN and 1PE-3PE count the pixel as within
    every threshold; refused, naming the result, the window, the GT file and the pixel. One outside the GT's valid
    pixels is not scored, so it is no matter."""
    spans, gts, valids, preds, rates = _case(tmp_path, seed=6)
    gt = _gt_folder(tmp_path, gts, valids, spans)
    rates = [r.copy() for r in rates]
    (y, x), (y2, x2) = np.argwhere(valids[1])[0], np.argwhere(~valids[2])[0]
    rates[2][1, y2, x2] = np.nan
    good = evaluate_dsec_flow(_result(tmp_path / "a.h5", spans, rates), gt)
    assert all(math.isfinite(v) for v in good["pooled"].values())
    rates[1][0, y, x] = np.nan
    with pytest.raises(DsecFlowError, match=rf"b.h5: window 1's flow is NaN/inf at 1 pixel.*000002.png .*x = {x}, "
                                            rf"y = {y}"):
        evaluate_dsec_flow(_result(tmp_path / "b.h5", spans, rates), gt)


def test_submission_refuses_a_folder_holding_other_pngs(tmp_path):
    """A folder already holding PNGs the csv does not name (another sequence's submission) was written into, the
    two mixed without a word: refused before anything is written. Its own PNGs (a run again) are replaced."""
    spans, gts, valids, preds, rates = _case(tmp_path, seed=7)
    pred = _result(tmp_path / "r.h5", spans, rates)
    csv = tmp_path / "seq.csv"
    csv.write_text("".join(f"{a}, {b}, {2 * i}\n" for i, (a, b) in enumerate(spans)))
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "000001.png").write_bytes(b"another sequence's")
    with pytest.raises(DsecFlowError, match="sub: holds 1 PNG.*seq.csv does not name .*000001.png"):
        write_submission(pred, csv, sub)
    assert sorted(p.name for p in sub.iterdir()) == ["000001.png"]
    (sub / "000001.png").unlink()
    (sub / "000002.png").write_bytes(b"an earlier run's")
    assert len(write_submission(pred, csv, sub)["written"]) == 4
    np.testing.assert_allclose(read_flow_png(sub / "000002.png")[0], preds[1], rtol=0, atol=0.5 / 128 + 1e-4)


def test_a_result_cropped_to_its_flow_region_is_warned_about(tmp_path):
    """``cmax predict``'s default central crop (``flow_outside_region = "zero"``) scores, and submits, the GT's pixels
    outside its ``flow_region`` as zero flow: said, as ``cmax evaluate`` says it on MVSEC; not for the whole image
    (``--full-sensor``)."""
    spans, gts, valids, preds, rates = _case(tmp_path, seed=6)
    gt = _gt_folder(tmp_path, gts, valids, spans)
    csv = tmp_path / "seq.csv"
    csv.write_text("".join(f"{a}, {b}, {i}\n" for i, (a, b) in enumerate(spans)))
    for name, box, zero, warned in (("crop", [2, 1, 4, 3], "zero", True), ("full", [0, 0, W, H], "none", False),
                                    ("whole", [0, 0, W, H], "zero", False)):
        pred = _result(tmp_path / f"{name}.h5", spans, rates,
                       more={"flow_region": box, "flow_outside_region": zero})
        for run in (lambda p=pred: evaluate_dsec_flow(p, gt),
                    lambda p=pred, n=name: write_submission(p, csv, tmp_path / f"sub_{n}")):
            if warned:
                with pytest.warns(UserWarning, match=r"covers only its flow_region \(x0, y0, w, h\) = \(2, 1, 4, 3\) "
                                                     rf"of the {H} x {W} image, zero outside it"):
                    run()
            else:
                with warnings.catch_warnings():
                    warnings.simplefilter("error")
                    run()
    pred = _result(tmp_path / "bad.h5", spans, rates,
                   more={"flow_region": "everywhere", "flow_outside_region": "zero"})
    with pytest.raises(DsecFlowError, match="attribute flow_region is 'everywhere', not four numbers"):
        evaluate_dsec_flow(pred, gt)


def test_score_files_make_a_table(tmp_path, capsys):
    """``cmax evaluate-dsec-flow --out`` files of two methods: ``cmax tables`` lays out their pooled figures per
    sequence (the GT's sequence folder), notes a result short of windows, and refuses the same method twice."""
    from eval.tables import TableError, dsec_flow_table
    from scripts.cli import main

    spans, gts, valids, preds, rates = _case(tmp_path, seed=6)
    gt = _gt_folder(tmp_path / "zurich_city_11_a", gts, valids, spans)
    a = _result(tmp_path / "a.h5", spans, rates)
    b = _result(tmp_path / "b.h5", spans[:3], [r * 0.5 for r in rates[:3]], more={"method": "learned_flow"})
    ma = evaluate_dsec_flow(a, gt, tmp_path / "scores" / "a.json")
    mb = evaluate_dsec_flow(b, gt, tmp_path / "scores" / "b.json")
    assert ma["sequence"] == "zurich_city_11_a" and (ma["method"], mb["method"]) == ("patch_flow", "learned_flow")
    assert main(["tables", str(tmp_path / "scores")]) == 0
    text = capsys.readouterr().out
    f = ma["pooled"]
    assert (f"| patch_flow | {f['epe_px']:.3f} | {f['1pe_percent']:.2f} | {f['3pe_percent']:.2f} | "
            f"{f['ae_deg']:.2f} |") in text
    assert "| learned_flow | " in text and "zurich_city_11_a EPE" in text
    assert "Windows scored of the GT's: learned_flow, zurich_city_11_a: 3 / 4." in text
    # --out: written, and a file replaced is said (as the MVSEC tables' --out; it was not)
    for said in ("", " (replaced)"):
        assert main(["tables", str(tmp_path / "scores"), "--out", str(tmp_path / "t.md")]) == 0
        assert capsys.readouterr().err == f"cmax tables: -> {tmp_path / 't.md'}{said}\n"
        assert (tmp_path / "t.md").read_text() == text
    evaluate_dsec_flow(a, gt, tmp_path / "scores" / "again.json")
    with pytest.raises(TableError, match="patch_flow on zurich_city_11_a is also in"):
        dsec_flow_table(sorted((tmp_path / "scores").glob("*.json")))


def test_tables_out_is_not_one_of_the_score_files(tmp_path, capsys):
    """``cmax tables SCORES --out SCORES/a.json``: the score file the table is made from is refused as ``--out`` (as a
    metrics.json is), found in a folder as given itself; found in a folder it was replaced by the table."""
    from scripts.cli import main

    spans, gts, valids, preds, rates = _case(tmp_path, seed=6)
    gt = _gt_folder(tmp_path / "zurich_city_11_a", gts, valids, spans)
    scores = tmp_path / "scores" / "a.json"
    evaluate_dsec_flow(_result(tmp_path / "a.h5", spans, rates), gt, scores)
    before = scores.read_bytes()
    for args in ([str(scores.parent)], [str(scores)]):
        assert main(["tables", *args, "--out", str(scores)]) == 2
        out, err = capsys.readouterr()
        assert "the tables are made from; name another file" in err and not out
        assert scores.read_bytes() == before


def test_encoding_range_ends_exactly_at_0_and_65535():
    """The codes 0 and 65535 (-256 px and 255.9921875 px) are written as they are, without a warning; one 128th
    of a pixel beyond either end is clipped to it and counted."""
    flow = np.array([-256.0, 255.9921875]).reshape(2, 1, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = encode_flow_png(flow)
    assert (int(a[0, 0, 0]), int(a[0, 0, 1])) == (0, 65535)
    flow = np.array([-256.0078125, 256.0]).reshape(2, 1, 1)
    with pytest.warns(UserWarning, match="2 flow value"):
        a = encode_flow_png(flow)
    assert (int(a[0, 0, 0]), int(a[0, 0, 1])) == (0, 65535)


def test_an_error_of_exactly_n_pixels_is_not_above_n():
    """nPE counts the pixels whose endpoint error is above n px: errors of exactly 1, 2 and 3 px (exact in binary)
    are within their own threshold."""
    gt = np.zeros((2, 1, 4))
    pred = np.array([[[1.0, 2.0, 0.0, 3.5]], [[0.0, 0.0, 3.0, 0.0]]])
    s = flow_errors(pred, gt, np.ones((1, 4), dtype=bool))
    assert (s["n"], s["over_1"], s["over_2"], s["over_3"]) == (4, 3, 2, 1)
    assert s["epe_sum"] == 9.5


def test_result_windows_match_the_gt_spans_to_one_microsecond_either_way(tmp_path):
    """A result window whose start and end are each within 1 us of a GT window's (either side) is that window's;
    2 us off at either end, it is not."""
    spans, gts, valids, preds, rates = _case(tmp_path, seed=7)
    gt = _gt_folder(tmp_path, gts, valids, spans)
    shifted = [(spans[0][0] - 1, spans[0][1] + 1), (spans[1][0] + 1, spans[1][1] - 1),
               (spans[2][0] - 2, spans[2][1]), (spans[3][0], spans[3][1] + 2)]
    m = evaluate_dsec_flow(_result(tmp_path / "r.h5", shifted, rates), gt)
    assert m["n_scored"] == 2 and m["missing"] == ["000004.png", "000006.png"]


def test_a_flow_region_one_pixel_short_of_any_edge_is_warned_about(tmp_path):
    """The crop warning is given where the flow_region leaves out even one column or row at any edge."""
    spans, gts, valids, preds, rates = _case(tmp_path, seed=8)
    gt = _gt_folder(tmp_path, gts, valids, spans)
    for box in ([1, 0, W - 1, H], [0, 1, W, H - 1], [0, 0, W - 1, H], [0, 0, W, H - 1]):
        pred = _result(tmp_path / "r.h5", spans, rates, more={"flow_region": box, "flow_outside_region": "zero"})
        with pytest.warns(UserWarning, match="covers only its flow_region"):
            evaluate_dsec_flow(pred, gt)
