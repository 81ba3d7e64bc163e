"""Result tables: layout, published rows, loading metrics.json folders, and conflicts."""

import dataclasses
import json

import pytest

from eval.tables import (
    PUBLISHED_FLOW,
    DepthRow,
    EgomotionRow,
    FlowRow,
    Results,
    TableError,
    depth_table,
    egomotion_table,
    flow_table,
    load_results,
    results_tables,
    tables_from_dirs,
    write_text_atomic,
)


def ours():
    return FlowRow("ours", {("outdoor_day1", 1): (0.3456, 0.04), ("indoor_flying1", 4): (2.1, 20.25)},
                   protocol="evflownet")


def test_published_numbers_are_the_papers():
    zhu = next(r for r in PUBLISHED_FLOW if r.method == "Zhu et al. 2019")
    evf = next(r for r in PUBLISHED_FLOW if r.method == "EV-FlowNet")
    assert zhu.results[("outdoor_day1", 1)] == (0.32, 0.0)
    assert zhu.results[("indoor_flying3", 4)] == (3.18, 47.8)
    assert evf.results[("indoor_flying2", 1)] == (1.72, 15.1)
    assert evf.results[("indoor_flying1", 4)] == (2.25, 24.7)
    assert all(r.published for r in PUBLISHED_FLOW)



def test_every_published_number_is_mvsec_mds():
    """Each published figure as MVSEC.md section 6 quotes the paper (the test above checked four of the 32 flow
    figures and none of the depth table's: a digit swapped elsewhere passed)."""
    from eval.tables import PUBLISHED_DEPTH, PUBLISHED_EGOMOTION

    seqs = ("outdoor_day1", "indoor_flying1", "indoor_flying2", "indoor_flying3")
    doc = {"Zhu et al. 2019": {1: "0.32 / 0.0, 0.58 / 0.0, 1.02 / 4.0, 0.87 / 3.0",
                               4: "1.30 / 9.7, 2.18 / 24.2, 3.85 / 46.8, 3.18 / 47.8"},
           "EV-FlowNet": {1: "0.49 / 0.2, 1.03 / 2.2, 1.72 / 15.1, 1.53 / 11.9",
                          4: "1.23 / 7.3, 2.25 / 24.7, 4.05 / 45.3, 3.45 / 39.7"}}
    expected = {method: {(seq, dt): tuple(float(v) for v in cell.split(" / "))
                         for dt, text in by_dt.items() for seq, cell in zip(seqs, text.split(", "), strict=True)}
                for method, by_dt in doc.items()}
    assert {r.method: r.results for r in PUBLISHED_FLOW} == expected
    assert {r.method: r.results for r in PUBLISHED_EGOMOTION} == {"Zhu et al. 2019": {"outdoor_day1": (7.74, 0.00867)},
                                                                  "SFMLearner": {"outdoor_day1": (16.27, 0.00939)}}
    depth = {"outdoor_day1": "2.72/3.84/4.40", "outdoor_night1": "3.13/4.02/4.89", "outdoor_night2": "2.19/3.15/3.92",
             "outdoor_night3": "2.86/4.46/5.05"}
    assert [(r.method, r.results) for r in PUBLISHED_DEPTH] == [
        ("Zhu et al. 2019", {seq: dict(zip((10, 20, 30), map(float, text.split("/")), strict=True))
                             for seq, text in depth.items()})]
    assert all(r.published for r in (*PUBLISHED_FLOW, *PUBLISHED_EGOMOTION, *PUBLISHED_DEPTH))


def test_flow_table_markdown_layout():
    text = flow_table([ours()], "markdown", include_published=True)
    lines = text.splitlines()
    assert lines[0] == ("| Block | Method | outdoor_day1 AEE | outdoor_day1 % Outlier | indoor_flying1 AEE | "
                        "indoor_flying1 % Outlier | indoor_flying2 AEE | indoor_flying2 % Outlier | "
                        "indoor_flying3 AEE | indoor_flying3 % Outlier |")
    assert lines[2] == "| dt = 1 frame | ours | 0.35 | <0.05 | - | - | - | - | - | - |"  # (0.04: not 0.0)
    assert lines[3] == ("| dt = 1 frame | Zhu et al. 2019 (published) | 0.32 | 0.0 | 0.58 | 0.0 | "
                        "1.02 | 4.0 | "
                        "0.87 | 3.0 |")
    assert lines[5] == "| dt = 4 frames | ours | - | - | 2.10 | 20.2 | - | - | - | - |"
    assert lines[7].startswith("| dt = 4 frames | EV-FlowNet (published) | 1.23 | 7.3 | 2.25 | 24.7 |")
    assert "Protocol: evflownet" in text
    assert "(published)" not in flow_table([ours()], "markdown")
    only_dt1 = FlowRow("fast", {("indoor_flying2", 1): (1.0, 2.0)})
    text = flow_table([only_dt1])
    assert "dt = 4 frames | fast" not in text and "dt = 1 frame | fast" in text


def test_flow_table_latex():
    text = flow_table([ours()], "latex", include_published=True)
    assert r"\multicolumn{2}{c}{outdoor\_day1}" in text
    assert r"\cmidrule(lr){2-3}" in text and r"\cmidrule(lr){8-9}" in text
    assert r"Method & AEE & \% Outlier" in text
    assert r"\multicolumn{9}{l}{dt = 4 frames} \\" in text
    assert r"Zhu et al. 2019 (published) & 0.32 & 0.0 & 0.58 & 0.0 & 1.02 & 4.0 & 0.87 & 3.0 \\" in text
    assert text.count(r"\midrule") == 3  # (two, and the comment naming the package)
    assert text.startswith("% needs \\usepackage{booktabs}")  # (its rules are booktabs')
    with pytest.raises(TableError, match="unknown table format"):
        flow_table([], "html")


def test_egomotion_and_depth_tables():
    text = egomotion_table([EgomotionRow("ours", {"outdoor_day1": (8.0, 0.009)}, arre_norm="angle")],
                           include_published=True)
    assert "| ours | 8.00 | 0.00900 |" in text
    assert "| Zhu et al. 2019 (published) | 7.74 | 0.00867 |" in text
    assert "| SFMLearner (published) | 16.27 | 0.00939 |" in text
    assert "ours: angle" in text
    row = DepthRow("ours", {"outdoor_day1": {10: 2.5, 20: 3.5, 30: 4.25}})
    text = depth_table([row], include_published=True)
    assert "| ours | 2.50 | 3.50 | 4.25 | - | - | - |" in text
    assert "| Zhu et al. 2019 (published) | 2.72 | 3.84 | 4.40 | 3.13 | 4.02 | 4.89 | 2.19 |" in text


def write(path, **data):
    path.mkdir(parents=True, exist_ok=True)
    (path / "metrics.json").write_text(json.dumps(data))


def flow_entry(seq, dt, aee, out, proto="evflownet", method="cmax"):
    return dict(method=method, sequence=seq, dt=dt, protocol={"name": proto},
                sequence_metrics={"aee": aee, "outlier_pct": out, "n_windows": 10})


def test_load_results_and_tables_from_dirs(tmp_path):
    write(tmp_path / "a" / "if1_dt1", **flow_entry("indoor_flying1", 1, 0.6, 0.1))
    write(tmp_path / "a" / "if1_dt4", **flow_entry("indoor_flying1", 4, 2.0, 22.0))
    write(tmp_path / "b", **flow_entry("indoor_flying1", 1, 0.9, 1.0, method="net"),
          egomotion={"arpe_deg": 9.0, "arre_rad": 0.01, "arre_norm": "frobenius"},
          depth={"10": 2.0, "20": 3.0, "30": 4.0})
    res = load_results([tmp_path / "a", tmp_path / "b"])
    assert [r.method for r in res.flow] == ["cmax", "net"]
    assert res.flow[0].results == {("indoor_flying1", 1): (0.6, 0.1), ("indoor_flying1", 4): (2.0, 22.0)}
    assert res.egomotion[0].results == {"indoor_flying1": (9.0, 0.01)}
    assert res.depth[0].results == {"indoor_flying1": {10: 2.0, 20: 3.0, 30: 4.0}}
    text = tables_from_dirs([tmp_path / "a", tmp_path / "b"], "markdown", include_published=True)
    assert "| dt = 1 frame | cmax | - | - | 0.60 | 0.1 |" in text
    assert "| dt = 1 frame | net | - | - | 0.90 | 1.0 |" in text
    assert "ARPE (deg)" in text and "10 m" in text
    # other columns (simulated sequences): all three tables take them
    text = results_tables(res, "markdown", sequences=["indoor_flying1"])
    assert "| dt = 1 frame | net | 0.90 | 1.0 |" in text
    assert "| net | 9.00 | 0.01000 |" in text and "| net | 2.00 | 3.00 | 4.00 |" in text
    assert "Frames left out" not in text
    # depth frames left out for a non-finite prediction are said in the caption
    write(tmp_path / "c", **flow_entry("indoor_flying2", 1, 0.9, 1.0, method="inf"), depth={"10": 2.0, "20": 3.0,
          "30": 4.0}, depth_details={"skipped": {"nonfinite_prediction_10m": 0, "nonfinite_prediction_30m": 3,
                                                 "no_gt_depth_or_events": 5}})
    text = results_tables(load_results([tmp_path / "c"]), "markdown", sequences=["indoor_flying2"])
    assert "the prediction is not finite (NaN or -inf; an infinite depth is scored at the 30 m cap since 2026-12-15, " \
           "left out before) on a pixel it scores: inf, indoor_flying2: 3 at 30 m." in text
    assert "outdoor_day1" not in text


def test_load_results_errors(tmp_path):
    write(tmp_path / "a", **flow_entry("indoor_flying1", 1, 0.6, 0.1))
    write(tmp_path / "b", **flow_entry("indoor_flying1", 1, 0.7, 0.1))
    with pytest.raises(TableError, match="already given by") as info:
        load_results([tmp_path / "a", tmp_path / "b"])
    # the duplicate is reported as itself (not as a bad field), with the way out
    assert "bad or missing field" not in str(info.value) and "--method NAME" in str(info.value)
    write(tmp_path / "c", **flow_entry("indoor_flying2", 1, 0.7, 0.1, proto="standard"))
    with pytest.raises(TableError, match="mixes protocols"):
        load_results([tmp_path / "a", tmp_path / "c"])
    write(tmp_path / "d", **flow_entry("indoor_flying2", 1, 0.7, 0.1, proto="standard", method="other"))
    with pytest.raises(TableError, match="different protocols"):
        load_results([tmp_path / "a", tmp_path / "d"])
    assert len(load_results([tmp_path / "a", tmp_path / "d"], allow_mixed_protocols=True).flow) == 2
    (tmp_path / "e").mkdir()
    with pytest.raises(TableError, match="no metrics.json"):
        load_results([tmp_path / "e"])
    write(tmp_path / "f", method="x", sequence="s", dt=1, sequence_metrics={"aee": 1.0})
    with pytest.raises(TableError, match="sequence_metrics/outlier_pct"):
        load_results([tmp_path / "f"])
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "metrics.json").write_text("{not json")
    with pytest.raises(TableError, match="cannot read"):
        load_results([tmp_path / "g"])
    (tmp_path / "g" / "metrics.json").write_bytes(b"\xff\xfe\x00{")  # not text at all (a binary file so named)
    with pytest.raises(TableError, match=r"g/metrics.json: cannot read \(.*utf-8"):
        load_results([tmp_path / "g"])
    with pytest.raises(TableError, match="not a folder"):
        load_results([tmp_path / "missing"])


def test_another_format_or_a_newer_format_version_is_refused(tmp_path):
    """A metrics.json of a newer cmax evaluate, or another tool's metrics.json found by the recursive search, was
    tabulated without a word: a TableError naming the file and what it is; cmax evaluate's own and a hand-written
    one (no format) are read."""
    from eval.evaluate import METRICS_FORMAT, METRICS_VERSION

    write(tmp_path / "a", **flow_entry("indoor_flying1", 1, 0.6, 0.1), format=METRICS_FORMAT,
          format_version=METRICS_VERSION)
    write(tmp_path / "b", **flow_entry("indoor_flying2", 1, 0.6, 0.1))
    assert len(load_results([tmp_path / "a", tmp_path / "b"]).flow[0].results) == 2
    # an integral float is the version it holds, as in a result file's attribute (cmax.result_file's one rule)
    write(tmp_path / "a", **flow_entry("indoor_flying1", 1, 0.6, 0.1), format=METRICS_FORMAT,
          format_version=float(METRICS_VERSION))
    assert len(load_results([tmp_path / "a", tmp_path / "b"]).flow[0].results) == 2
    for version, message in ((METRICS_VERSION + 1, rf"format_version {METRICS_VERSION + 1}: written by a newer cmax "
                                                   rf"evaluate, and these tables read format_version "
                                                   rf"{METRICS_VERSION} \(at most\)"),
                             ("2", "format_version is '2', not a format version")):
        write(tmp_path / "a", **flow_entry("indoor_flying1", 1, 0.6, 0.1), format=METRICS_FORMAT,
              format_version=version)
        with pytest.raises(TableError, match=rf"a/metrics\.json: {message}"):
            load_results([tmp_path])
    write(tmp_path / "a", **flow_entry("indoor_flying1", 1, 0.6, 0.1), format="lightning-metrics")
    with pytest.raises(TableError, match=r"a/metrics\.json: format 'lightning-metrics' is not a cmax evaluation's "
                                         r"\('cmax-metrics'\)"):
        load_results([tmp_path])


def test_write_text_atomic(tmp_path):
    path = write_text_atomic(tmp_path / "sub" / "t.md", "hello\n")
    assert path.read_text() == "hello\n"
    write_text_atomic(path, "again\n")
    assert path.read_text() == "again\n" and [p.name for p in path.parent.iterdir()] == ["t.md"]


def test_bad_field_types_are_table_errors(tmp_path):
    import json

    from eval.tables import TableError, load_results

    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps(
        {"method": "m", "sequence": "s", "dt": 1, "sequence_metrics": {"aee": None, "outlier_pct": 1.0}}))
    with pytest.raises(TableError, match=r"metrics\.json: sequence_metrics/aee must be a real number, got None"):
        load_results([folder])
    (folder / "metrics.json").write_text(json.dumps(
        {"method": "m", "sequence": "s", "egomotion": {"arpe_deg": 1.0}}))
    with pytest.raises(TableError, match="arre_rad"):
        load_results([folder])


def test_partial_coverage_is_stated(tmp_path):
    def write(name, method, n, total, ego_n):
        d = tmp_path / name
        d.mkdir()
        (d / "metrics.json").write_text(json.dumps({
            "method": method, "sequence": "indoor_flying1", "dt": 1,
            "sequence_metrics": {"aee": 0.5, "outlier_pct": 1.0, "n_windows": n, "n_windows_total": total},
            "egomotion": {"arpe_deg": 5.0, "arre_rad": 0.001, "n_windows": ego_n}}))

    write("a", "full", 16, 16, 16)
    write("b", "gappy", 12, 16, 11)
    res = load_results([tmp_path])
    assert res.flow[1].coverage == {("indoor_flying1", 1): (12, 16)}
    assert res.egomotion[1].coverage == {"indoor_flying1": (11, 16)}
    flow = flow_table(res.flow)
    assert ("Cells over part of the windows (a flagged window, or one the metric cannot score, is left out; "
            "scored / evaluated): gappy, indoor_flying1, dt = 1: 12 / 16.") in flow
    assert "full," not in flow
    ego = egomotion_table(res.egomotion, sequences=("indoor_flying1",))
    assert "gappy, indoor_flying1: 11 / 16." in ego and "full," not in ego
    # every window scored: no note
    assert "part of the windows" not in (flow_table(res.flow[:1])
                                         + egomotion_table(res.egomotion[:1], sequences=("indoor_flying1",)))


def test_table_cells_that_are_no_real_number_are_refused_naming_the_cell():
    """A bool figure was shown as 1.00, a numeric string as its number, a complex one was float()'s bare TypeError
    (numpy's complex its real part, with a ComplexWarning), and a float32 NaN was shown as "nan", not "-"."""
    import numpy as np

    for bad, shown in ((True, r"True \(bool\)"), ("0.5", r"'0.5' \(str\)"), (0.5 + 1j, r"\(0\.5\+1j\) \(complex\)"),
                       (np.complex128(0.5), r"np\.complex128\(0\.5\+0j\) \(complex128\)")):
        with pytest.raises(TableError, match=rf"^ours, outdoor_day1, dt = 1: AEE must be a real number, got {shown}"):
            flow_table([FlowRow("ours", {("outdoor_day1", 1): (bad, 1.0)})])
        with pytest.raises(TableError, match=rf"^ours, outdoor_day1: ARRE must be a real number, got {shown}"):
            egomotion_table([EgomotionRow("ours", {"outdoor_day1": (1.0, bad)})])
        with pytest.raises(TableError, match=rf"^ours, outdoor_day1: depth error at 20 m must be a real number, got "
                                             rf"{shown}"):
            depth_table([DepthRow("ours", {"outdoor_day1": {10: 1.0, 20: bad, 30: 1.0}})])
    text = flow_table([FlowRow("ours", {("outdoor_day1", 1): (np.float32("nan"), np.float32(2.25))})])
    assert "| dt = 1 frame | ours | - | 2.2 | - | - |" in text
    text = depth_table([DepthRow("ours", {"outdoor_day1": {10: np.float32("inf"), 20: np.int64(3), 30: 4.0}})])
    assert "| ours | - | 3.00 | 4.00 |" in text


def test_metrics_json_figures_and_dt_of_the_wrong_kind_are_refused(tmp_path):
    """load_results read a bool or string figure as a number (true as 1.00) and truncated dt 1.5 to 1."""
    for i, (entry, message) in enumerate((
            (flow_entry("indoor_flying1", 1, True, 0.1), r"sequence_metrics/aee must be a real number, got True"),
            (flow_entry("indoor_flying1", 1, 0.6, "0.1"), r"sequence_metrics/outlier_pct must be a real number"),
            (flow_entry("indoor_flying1", 1.5, 0.6, 0.1), r"dt must be an integer, got 1\.5"),
            (dict(flow_entry("indoor_flying1", 1, 0.6, 0.1), egomotion={"arpe_deg": "9", "arre_rad": 0.01}),
             r"egomotion/arpe_deg must be a real number, got '9'"),
            (dict(flow_entry("indoor_flying1", 1, 0.6, 0.1), depth={"10": False}), r"depth/10 must be a real number"))):
        write(tmp_path / str(i), **entry)
        with pytest.raises(TableError, match=message):
            load_results([tmp_path / str(i)])


def test_bool_settings_must_be_bools(tmp_path):
    """include_published="no" appended the published rows, allow_mixed_protocols="no" allowed mixed protocols and
    a row's published="no" marked it "(published)"."""
    for fn in (flow_table, egomotion_table, depth_table):
        with pytest.raises(TableError, match=r"^include_published must be True or False, got 'no' \(str\)"):
            fn([], include_published="no")
    with pytest.raises(TableError, match=r"^include_published must be True or False, got 0 \(int\)"):
        results_tables(Results([], [], []), include_published=0)
    with pytest.raises(TableError, match=r"^ours: published must be True or False, got 'no'"):
        flow_table([FlowRow("ours", {("outdoor_day1", 1): (1.0, 2.0)}, published="no")])
    write(tmp_path / "a", **flow_entry("indoor_flying1", 1, 0.6, 0.1))
    with pytest.raises(TableError, match=r"^allow_mixed_protocols must be True or False, got 'no'"):
        load_results([tmp_path / "a"], allow_mixed_protocols="no")
    with pytest.raises(TableError, match=r"^include_published must be True or False, got 'yes'"):
        tables_from_dirs([tmp_path / "a"], include_published="yes")
    assert "(published)" not in tables_from_dirs([tmp_path / "a"], include_published=False)


def test_a_row_of_two_arre_norms_is_refused_naming_both_files(tmp_path):
    """A method's row took the ARRE norm of the first metrics file read: a later file's frobenius ARRE (sqrt(2) x
    the angle) was captioned as an angle. Two norms in one row are refused naming both files; one is read."""
    ego = {"arpe_deg": 9.0, "arre_rad": 0.01}
    write(tmp_path / "a", method="cmax", sequence="outdoor_day1", egomotion=dict(ego, arre_norm="angle"))
    write(tmp_path / "b", method="cmax", sequence="outdoor_day2", egomotion=dict(ego, arre_norm="frobenius"))
    with pytest.raises(TableError, match=r"b/metrics\.json: egomotion of cmax / outdoor_day2 states ARRE norm "
                                         r"'frobenius', while \S*a/metrics\.json states ARRE norm 'angle'; a row's "
                                         r"ARRE is in one norm"):
        load_results([tmp_path])
    # a file that states no norm beside one that does: the caption would state the one for both
    write(tmp_path / "b", method="cmax", sequence="outdoor_day2", egomotion=ego)
    with pytest.raises(TableError, match=r"b/metrics\.json: .* states no ARRE norm, while \S*a/metrics\.json "
                                         r"states ARRE norm 'angle'"):
        load_results([tmp_path])
    # a rotation-only file (no ARPE) in the other norm is refused alike
    write(tmp_path / "b", method="cmax", sequence="outdoor_day2", rotation={"arre_rad": 0.01, "arre_norm": "frobenius"})
    with pytest.raises(TableError, match="states ARRE norm 'frobenius', while"):
        load_results([tmp_path])
    # one norm in the row, or two norms in two rows (each captioned with its own): read
    write(tmp_path / "b", method="cmax", sequence="outdoor_day2", egomotion=dict(ego, arre_norm="angle"))
    assert [r.arre_norm for r in load_results([tmp_path]).egomotion] == ["angle"]
    write(tmp_path / "b", method="net", sequence="outdoor_day1", egomotion=dict(ego, arre_norm="frobenius"))
    res = load_results([tmp_path])
    assert "cmax: angle; net: frobenius." in egomotion_table(res.egomotion)


def test_depth_cells_over_part_of_the_windows_are_stated(tmp_path):
    """The depth table said only which frames a non-finite prediction left out: a cell over the few windows that
    had a GT depth frame near and events (cmax evaluate's depth_details per_threshold n_frames) read as one over
    all of them. It now has the flow's and egomotion's coverage note, per threshold; without the counts (an
    older or hand-written file), or with every window scored, no note."""
    def entry(method, n_frames, **extra):
        return dict(method=method, sequence="outdoor_day1", depth={"10": 2.0, "20": 3.0, "30": None},
                    depth_details={"per_threshold": {c: {"error_m": 1.0, "n_frames": n, "n_empty": 16 - n}
                                                     for c, n in zip(("10", "20", "30"), n_frames, strict=True)},
                                   "skipped": {"no_gt_depth_or_events": 4}}, **extra)

    flow = {"sequence_metrics": {"aee": 0.5, "outlier_pct": 1.0, "n_windows": 16, "n_windows_total": 16}, "dt": 1}
    write(tmp_path / "a", **entry("gappy", (12, 10, 0), **flow))
    write(tmp_path / "b", **entry("full", (16, 16, 16), **flow))
    # windows and section (as cmax evaluate writes them): those outside the section are not counted
    windows = [{"k": k, "t0_s": float(k), "t1_s": k + 1.0} for k in range(20)]
    write(tmp_path / "c", **entry("sectioned", (16, 16, 12)), windows=windows,
          section={"t_start_s": 2.0, "t_end_s": 18.0})
    write(tmp_path / "d", **entry("old", (12, 12, 12), **flow))
    old = json.loads((tmp_path / "d" / "metrics.json").read_text())
    del old["depth_details"]["per_threshold"]
    (tmp_path / "d" / "metrics.json").write_text(json.dumps(old))
    res = load_results([tmp_path], allow_mixed_protocols=True)  # (c scores a section, the others every window)
    assert res.depth[0].coverage == {"outdoor_day1": {10: (12, 16), 20: (10, 16), 30: (0, 16)}}
    text = depth_table(res.depth)
    assert ("Cells over part of the windows (a flagged window, one without a GT depth frame near its start or "
            "without events, one without an event pixel of GT depth below the threshold, or one whose prediction "
            "is not finite there, is left out; scored / evaluated): gappy, outdoor_day1: 12 / 16 at 10 m, "
            "10 / 16 at 20 m, 0 / 16 at 30 m; sectioned, outdoor_day1: 12 / 16 at 30 m.") in text
    note = text[text.index("Cells over part"):text.index("A '-' cell")]
    assert "full, outdoor" not in note and "old, outdoor" not in note
    same = DepthRow("m", {"outdoor_day1": {10: 1.0, 20: 1.0, 30: 1.0}},
                    coverage={"outdoor_day1": {10: (9, 16), 20: (9, 16), 30: (9, 16)}})
    assert "m, outdoor_day1: 9 / 16 at 10, 20, 30 m." in depth_table([same])
    # a figure the file does not hold ("-") has no count to state
    assert "part of the windows" not in depth_table([DepthRow("m", {}, coverage=same.coverage)])
    assert "part of the windows" not in depth_table(res.depth[1:2] + res.depth[3:])


def _markdown_cells(line: str) -> list[str]:
    """A Markdown (GFM) table row's cells, as a renderer splits them: at each ``|`` not escaped by a backslash."""
    import re
    cells = re.split(r"(?<!\\)\|", line.strip())[1:-1]
    return [re.sub(r"\\(.)", r"\1", c.strip()) for c in cells]


def test_names_with_table_syntax_are_escaped():
    """A ``|`` in a method's name split its Markdown cell in two (every later figure sat one column to the right), a
    line break ended the row; in LaTeX a ``~`` printed as a space and a ``^`` stopped the document."""
    row = FlowRow("ours|v2\nrun~1^b", {("indoor_flying1", 1): (0.5, 1.0)})
    lines = flow_table([row], "markdown", sequences=["indoor_flying1"]).splitlines()
    header, body = _markdown_cells(lines[0]), _markdown_cells(lines[2])
    assert len(body) == len(header) == 4
    assert body == ["dt = 1 frame", "ours|v2 run~1^b", "0.50", "1.0"]
    text = flow_table([row], "latex", sequences=["indoor_flying1"])
    assert r"ours|v2 run\textasciitilde{}1\textasciicircum{}b & 0.50 & 1.0 \\" in text
    assert all(line.startswith(("\\", "%", " &", "ours", "Method")) for line in text.splitlines())


def test_published_egomotion_and_depth_rows_are_cited_and_left_out_where_they_have_no_figure():
    """The published egomotion and depth rows were added to any columns (a row of "-" on a simulated sequence) and
    their captions did not say where the numbers are from."""
    ego = [EgomotionRow("ours", {"sim_a": (8.0, 0.009)}, arre_norm="angle")]
    text = egomotion_table(ego, include_published=True, sequences=["sim_a"])
    assert "(published)" not in text and "Published rows" not in text
    text = egomotion_table(ego, include_published=True)
    assert "| SFMLearner (published) | 16.27 | 0.00939 |" in text
    assert "Published rows: as reported in Zhu et al. 2019 (CVPR), the egomotion table" in text
    deep = [DepthRow("ours", {"sim_a": {10: 2.5, 20: 3.5, 30: 4.25}})]
    text = depth_table(deep, include_published=True, sequences=["sim_a"])
    assert text.count("|\n") == 3 and "(published)" not in text
    text = depth_table(deep, include_published=True)
    assert "Published rows: as reported in Zhu et al. 2019 (CVPR), the depth table" in text
    assert "Zhu et al. 2019 (CVPR), the optical flow table" in flow_table([ours()], include_published=True)


def test_published_flow_rows_are_cited_only_where_shown():
    """The flow table's caption named the published rows under any columns, also where none of them has a figure
    (simulated sequences: no published row in any block); now only where one is shown, as the egomotion and depth
    tables' captions do."""
    row = FlowRow("ours", {("sim_a", 1): (0.5, 1.0)})
    text = flow_table([row], include_published=True, sequences=["sim_a"])
    assert "| ours | 0.50 | 1.0 |" in text and "(published)" not in text and "Published rows" not in text, text
    text = flow_table([row], include_published=True, sequences=["sim_a", "indoor_flying1"])
    assert "| Zhu et al. 2019 (published) |" in text and "Published rows: as reported in Zhu et al. 2019" in text


def test_egomotion_and_depth_tables_state_the_windows_dt(tmp_path):
    """The flow table has a block per dt; the egomotion and depth tables said nothing of their windows' length, so
    a dt = 1 result and a dt = 4 one sat side by side as if comparable."""
    ego = dict(egomotion={"arpe_deg": 9.0, "arre_rad": 0.01, "arre_norm": "angle"}, depth={"10": 2.0, "20": 3.0,
               "30": 4.0})
    write(tmp_path / "a", **flow_entry("sim_a", 4, 0.6, 0.1, method="stereo"), **ego)
    text = results_tables(load_results([tmp_path / "a"]), sequences=["sim_a"])
    ego_caption = next(line for line in text.splitlines() if line.startswith("ARPE in degrees"))
    depth_caption = next(line for line in text.splitlines() if line.startswith("Average depth error"))
    assert "Windows of dt = 4 frames." in ego_caption and "Windows of dt = 4 frames." in depth_caption
    write(tmp_path / "b", **flow_entry("sim_a", 1, 0.3, 0.1, method="net"), **ego)
    text = results_tables(load_results([tmp_path / "a", tmp_path / "b"]), sequences=["sim_a"])
    assert text.count("Windows of different lengths: sim_a: dt = 4 frames (stereo); dt = 1 frame (net).") == 2
    write(tmp_path / "b", **flow_entry("sim_b", 1, 0.3, 0.1, method="net"), **ego)
    text = results_tables(load_results([tmp_path / "a", tmp_path / "b"]), sequences=["sim_a", "sim_b"])
    assert text.count("Windows of different lengths: dt = 4 frames (sim_a); dt = 1 frame (sim_b).") == 2


def test_the_part_of_each_sequence_scored_is_stated_and_a_mix_is_refused(tmp_path):
    """No table said whether its cells score every window or the sequence's evaluated section (cmax evaluate
    --all-windows, or not), and a cell of each kind sat in one column unremarked."""
    section = {"kind": "seconds_after_first_event", "start": 222.4, "stop": 240.4, "t_start_s": 1.0, "t_end_s": 2.0}
    write(tmp_path / "a", **flow_entry("outdoor_day1", 1, 0.6, 0.1, method="cmax"), section=section,
          egomotion={"arpe_deg": 9.0, "arre_rad": 0.01, "arre_norm": "angle"})
    write(tmp_path / "b", **flow_entry("sim_a", 1, 0.3, 0.1, method="cmax"), section=None)
    text = results_tables(load_results([tmp_path / "a", tmp_path / "b"]), sequences=["outdoor_day1", "sim_a"])
    flow_caption = next(line for line in text.splitlines() if line.startswith("AEE in pixels"))
    assert ("Scored: outdoor_day1: the evaluated section, 222.4-240.4 s after the first event | sim_a: every "
            "window.") in flow_caption
    ego_caption = next(line for line in text.splitlines() if line.startswith("ARPE in degrees"))
    assert "Scored: outdoor_day1: the evaluated section, 222.4-240.4 s after the first event." in ego_caption
    write(tmp_path / "c", **flow_entry("outdoor_day1", 1, 0.4, 0.1, method="all"), section=None)
    with pytest.raises(TableError, match=r"outdoor_day1 is scored over the evaluated section, 222.4-240.4 s after "
                                         r"the first event in .*a.metrics.json and every window in .*c.metrics"):
        load_results([tmp_path / "a", tmp_path / "c"])
    text = flow_table(load_results([tmp_path / "a", tmp_path / "c"], allow_mixed_protocols=True).flow)
    assert ("Scored: outdoor_day1: the evaluated section, 222.4-240.4 s after the first event (cmax); "
            "every window (all).") in text


def test_every_table_says_how_many_windows_each_cell_averages(tmp_path):
    """Only a cell over fewer windows than were evaluated had its count said; a reader could not tell a cell over
    3 windows from one over 300 (nor the ARPE's count from the ARRE's)."""
    def entry(method, n, **extra):
        return dict(flow_entry("sim_a", 4, 0.5, 1.0, method=method), **extra,
                    sequence_metrics={"aee": 0.5, "outlier_pct": 1.0, "n_windows": n, "n_windows_total": n})

    write(tmp_path / "a", **entry("stereo", 29, egomotion={"arpe_deg": 9.0, "arre_rad": 0.01, "arre_norm": "angle",
                                                          "n_windows": 29, "arpe_n_windows": 27},
                                  depth={"10": 2.0, "20": 3.0, "30": 4.0},
                                  depth_details={"per_threshold": {"10": {"n_frames": 20}, "20": {"n_frames": 29},
                                                                   "30": {"n_frames": 29}}}))
    write(tmp_path / "b", **entry("patch", 29))
    write(tmp_path / "c", **entry("net", 31))
    del (m := json.loads((tmp_path / "c" / "metrics.json").read_text()))["sequence_metrics"]["n_windows"]
    (tmp_path / "c" / "metrics.json").write_text(json.dumps(m))
    text = results_tables(load_results([tmp_path]), sequences=["sim_a"])
    captions = [line for line in text.splitlines() if line and not line.startswith("|")]
    assert "Windows per cell: sim_a, dt = 4 frames: 29 (stereo, patch); not stated (net)." in captions[0]
    assert "Windows per cell: sim_a: 27 (ARPE), 29 (ARRE)." in captions[1]
    assert "Windows per cell: sim_a: 20 at 10 m, 29 at 20 m, 29 at 30 m." in captions[2]
    write(tmp_path / "b", **entry("patch", 31))
    (tmp_path / "c" / "metrics.json").unlink()
    assert "Windows per cell: sim_a, dt = 4 frames: 29 (stereo); 31 (patch)." in flow_table(
        load_results([tmp_path]).flow, sequences=["sim_a"], dts=[4])


def test_a_dash_cell_says_why(tmp_path):
    """A "-" was said nowhere: a method not evaluated on a sequence, an evaluation that scored no window (which had
    no row at all, as if never run) and a rotation-only result's ARPE looked alike."""
    write(tmp_path / "a", **flow_entry("sim_a", 1, 0.6, 0.1, method="patch"))
    write(tmp_path / "b", method="net", sequence="sim_a", dt=1, protocol={"name": "evflownet"},
          flow_not_evaluated={"n_windows_total": 4, "status_counts": {"pred_not_ok": 4}})
    write(tmp_path / "c", **flow_entry("sim_b", 1, 0.5, 0.1, method="rot"), rotation={"arre_rad": 0.01})
    write(tmp_path / "d", **flow_entry("sim_b", 4, 0.5, 0.1, method="deep"), depth={"10": None, "20": 2.0, "30": 3.0})
    text = results_tables(load_results([tmp_path]), sequences=["sim_a", "sim_b"])
    flow, ego, depth = [line for line in text.splitlines() if line and not line.startswith("|")]
    assert "| dt = 1 frame | net | - | - | - | - |" in text
    assert ("A '-' cell: no evaluation of that method on that sequence among the files; evaluated, no window scored "
            "(pred_not_ok 4) (net, sim_a, dt = 1).") in flow
    assert "| rot | - | - | - | 0.01000 |" in text
    assert ("A '-' cell: no evaluation of that method on that sequence among the files; ARPE of a rotation-only "
            "result (no translation) (rot, sim_b).") in ego
    assert "| deep | - | - | - | - | 2.00 | 3.00 |" in text
    assert "no frame scored at the threshold (deep, sim_b, 10 m)." in depth
    full = results_tables(load_results([tmp_path / "a"]), sequences=["sim_a"])
    assert "'-'" not in full


def test_a_sequence_evaluated_on_different_data_files_is_labelled(tmp_path):
    """Two recordings of one name (two simulated runs of sim_a with other seeds, or a file renamed by cmax evaluate
    --sequence) shared a column as if one recording."""
    ego = {"arpe_deg": 9.0, "arre_rad": 0.01, "arre_norm": "angle"}
    write(tmp_path / "a", **flow_entry("sim_a", 1, 0.6, 0.1, method="patch"),
          files={"data": "/runs/1/sim_a_data.hdf5"}, egomotion=ego)
    write(tmp_path / "b", **flow_entry("sim_a", 1, 0.4, 0.1, method="net"),
          files={"data": "/runs/1/sim_a_data.hdf5"})
    assert "different data files" not in results_tables(load_results([tmp_path]), sequences=["sim_a"])
    write(tmp_path / "c", **flow_entry("sim_a", 1, 0.5, 0.1, method="stereo"),
          files={"data": "/runs/2/sim_a_data.hdf5"}, egomotion=ego)
    text = results_tables(load_results([tmp_path]), sequences=["sim_a"])
    flow, ego = [line for line in text.splitlines() if line and not line.startswith("|")]
    assert ("Cells of one sequence evaluated on different data files (not one recording): sim_a: "
            "/runs/1/sim_a_data.hdf5 (patch, net); /runs/2/sim_a_data.hdf5 (stereo).") in flow
    assert "sim_a: /runs/1/sim_a_data.hdf5 (patch); /runs/2/sim_a_data.hdf5 (stereo)." in ego


def test_a_figure_that_rounds_to_zero_is_not_shown_as_zero():
    """A 0.0008 % outlier share was "0.0", the same as a method's exact 0.0 beside it (the demo's dt = 4 stereo and
    monocular rows on the indoor sequence)."""
    rows = [FlowRow("stereo", {("sim_a", 4): (0.23, 0.0008)}), FlowRow("mono", {("sim_a", 4): (0.33, 0.0)}),
            FlowRow("net", {("sim_a", 4): (0.004, 0.05)})]
    text = flow_table(rows, sequences=["sim_a"], dts=[4])
    assert "| dt = 4 frames | stereo | 0.23 | <0.05 |" in text and "| dt = 4 frames | mono | 0.33 | 0.0 |" in text
    assert "| dt = 4 frames | net | <0.005 | 0.1 |" in text
    assert "A '<0.005' / '<0.05' cell: a figure that is not 0 but rounds to 0 at its column's precision." in text
    assert r"stereo & 0.23 & $<$0.05 \\" in flow_table(rows, "latex", sequences=["sim_a"], dts=[4])
    assert "rounds to 0" not in flow_table(rows[1:2], sequences=["sim_a"], dts=[4])
    # a negative one likewise, as ">-0.005" (not "-0.00")
    text = flow_table([FlowRow("neg", {("sim_a", 4): (-0.004, 0.0)})], sequences=["sim_a"], dts=[4])
    assert "| dt = 4 frames | neg | >-0.005 | 0.0 |" in text


def test_the_dsec_table_says_the_windows_of_each_cell_and_why_one_is_missing(tmp_path):
    """The DSEC table said a cell's windows only where fewer than the GT's were scored, and a method without a
    score file of a sequence was a silent "-"."""
    from eval.tables import dsec_flow_table

    def score(name, method, seq, scored, total):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"protocol": "dsec_forward", "method": method, "sequence": seq,
                                    "pooled": {"epe_px": 1.0, "1pe_percent": 20.0, "3pe_percent": 5.0, "ae_deg": 3.0},
                                    "n_scored": scored, "n_gt_windows": total}))
        return path

    files = [score("a", "patch", "zurich_a", 10, 10), score("b", "net", "zurich_a", 8, 10),
             score("c", "patch", "zurich_b", 5, 5)]
    text = dsec_flow_table(files)
    assert "| net | 1.000 | 20.00 | 5.00 | 3.00 | - | - | - | - |" in text
    assert "Windows per cell: zurich_a: 10 (patch); 8 (net) | zurich_b: 5." in text
    assert "A '-' cell: no evaluation of that method on that sequence among the files." in text


def test_a_method_without_a_figure_in_the_columns_has_no_egomotion_or_depth_row():
    """As in the flow table (and for the published rows): the egomotion and depth tables gave a method whose results
    are for other sequences a row of "-" under the paper's columns."""
    ego = [EgomotionRow("sim", {"sim_a": (8.0, 0.009)}), EgomotionRow("real", {"outdoor_day1": (9.0, 0.01)})]
    text = egomotion_table(ego, include_published=True)
    assert "| sim |" not in text and "| real | 9.00 | 0.01000 |" in text and "| SFMLearner (published) |" in text
    deep = [DepthRow("sim", {"sim_a": {10: 1.0}}), DepthRow("real", {"outdoor_night1": {10: 2.0, 20: 3.0, 30: 4.0}})]
    text = depth_table(deep)
    assert "| sim |" not in text and "| real | - | - | - | 2.00 | 3.00 | 4.00 | - | - | - | - | - | - |" in text
    res = Results([], ego, deep)
    assert "ARPE" in results_tables(res) and "10 m" in results_tables(res)  # (real's figures)
    res = Results([FlowRow("sim", {("sim_a", 1): (1.0, 2.0)})], ego[:1], deep[:1])
    assert "ARPE" not in results_tables(res) and "10 m" not in results_tables(res)  # (not a header alone)
    assert "ARPE" in results_tables(res, include_published=True)  # (the published rows' own)


def test_a_protocol_changed_from_its_preset_is_not_tabulated_as_the_preset(tmp_path):
    """get_protocol("standard", event_mask="none") keeps the name "standard": the tables keyed protocols by name, so
    its figures (over every pixel, not those with events) were captioned "standard" and never refused as mixed."""
    from eval.protocols import get_protocol

    preset = json.loads(json.dumps(get_protocol("standard").to_dict()))
    changed = json.loads(json.dumps(get_protocol("standard", event_mask="none").to_dict()))
    write(tmp_path / "a", **dict(flow_entry("sim_a", 1, 0.6, 0.1, method="patch"), protocol=preset))
    write(tmp_path / "b", **dict(flow_entry("sim_a", 1, 0.4, 0.1, method="net"), protocol=changed))
    text = flow_table(load_results([tmp_path / "a"]).flow, sequences=["sim_a"])
    assert "Protocol: standard." in text
    assert "over the pixels with at least one event and a nonzero GT flow" in text
    with pytest.raises(TableError, match=r"different protocols: standard \(.*a.metrics.json\), standard \(changed: "
                                         r"event_mask='none'\) \(.*b.metrics.json\)"):
        load_results([tmp_path / "a", tmp_path / "b"])
    text = flow_table(load_results([tmp_path], allow_mixed_protocols=True).flow, sequences=["sim_a"])
    assert "Protocol: standard, standard (changed: event_mask='none')." in text


def test_a_protocol_of_its_own_name_is_labelled_by_it_and_told_apart_under_other_settings(tmp_path):
    """A name of no preset (``cmax evaluate --protocol-set``'s) labels the table by itself, not with every one of
    its settings; two files that give the name to different settings are refused as mixed, the second named
    with what differs."""
    from eval.protocols import get_protocol

    def proto(**kw):
        return json.loads(json.dumps(dataclasses.replace(get_protocol("standard"), **kw).to_dict()))

    uint8 = proto(name="standard+event_mask=uint8", event_mask="uint8")
    write(tmp_path / "a", **dict(flow_entry("sim_a", 1, 0.6, 0.1, method="patch"), protocol=uint8))
    write(tmp_path / "b", **dict(flow_entry("sim_a", 1, 0.4, 0.1, method="net"), protocol=uint8))
    text = flow_table(load_results([tmp_path / "a", tmp_path / "b"]).flow, sequences=["sim_a"])
    assert "Protocol: standard+event_mask=uint8." in text
    other = proto(name="standard+event_mask=uint8", event_mask="uint8", outlier_px=5.0)
    write(tmp_path / "c", **dict(flow_entry("sim_a", 1, 0.5, 0.1, method="other"), protocol=other))
    with pytest.raises(TableError, match=r"different protocols: standard\+event_mask=uint8 \(.*a.metrics.json\), "
                                         r"standard\+event_mask=uint8 \(other settings: outlier_px=5.0\)"):
        load_results([tmp_path / "a", tmp_path / "c"])


def test_a_methods_egomotion_and_depth_at_two_dts_of_one_sequence_are_two_rows(tmp_path):
    """A method's dt = 1 and dt = 4 egomotion (and depth) of one sequence were refused as given twice, though the
    flow table has a block per dt; they are now a row per dt, labelled with it. At two dts on different sequences
    (the demo's stereo row) they stay one row."""
    def ego(arpe, depth10):
        return dict(egomotion={"arpe_deg": arpe, "arre_rad": 0.01, "arre_norm": "angle"},
                    depth={"10": depth10, "20": 3.0, "30": 4.0})

    write(tmp_path / "a", **flow_entry("sim_a", 1, 0.3, 0.1, method="stereo"), **ego(9.0, 2.0))
    write(tmp_path / "b", **flow_entry("sim_a", 4, 0.6, 0.1, method="stereo"), **ego(5.0, 1.0))
    res = load_results([tmp_path])
    assert sorted(r.method for r in res.egomotion) == ["stereo (dt = 1)", "stereo (dt = 4)"]
    text = results_tables(res, sequences=["sim_a"])
    assert "| stereo (dt = 1) | 9.00 | 0.01000 |" in text and "| stereo (dt = 4) | 5.00 | 0.01000 |" in text
    assert "| stereo (dt = 1) | 2.00 | 3.00 | 4.00 |" in text and "| stereo (dt = 4) | 1.00 | 3.00 | 4.00 |" in text
    write(tmp_path / "b", **flow_entry("sim_b", 4, 0.6, 0.1, method="stereo"), **ego(5.0, 1.0))
    res = load_results([tmp_path])
    assert [r.method for r in res.egomotion] == ["stereo"] and [r.method for r in res.depth] == ["stereo"]
    assert res.egomotion[0].results == {"sim_a": (9.0, 0.01), "sim_b": (5.0, 0.01)}
    assert res.egomotion[0].dt == {"sim_a": 1, "sim_b": 4}
    # the same dt twice is still refused
    write(tmp_path / "b", **flow_entry("sim_a", 1, 0.6, 0.1, method="stereo"), **ego(5.0, 1.0))
    with pytest.raises(TableError, match="already given by"):
        load_results([tmp_path])
