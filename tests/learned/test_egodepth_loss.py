"""learned.egodepth_loss: every term logged, gradcheck of the temporal term and of the total (float64),
numba and torch backends agree, a two-step overfit on one stereo pair lowers every term."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmax.camera import PinholeCamera
from eval.calibration import read_camchain
from learned.egodepth_loss import EGODEPTH_TERMS, camera_flow_at_events, egodepth_loss
from learned.egodepth_network import EgoDepthNet
from learned.stereo_dataset import StereoEventWindowDataset, collate_stereo_windows
from learned.torch_loss import timestamp_loss
from tests.learned._egodepth_data import CROP, small_stereo_sequence


def _events(rng, n, h, w):
    return {"x": torch.tensor(rng.integers(0, w, n), dtype=torch.float64),
            "y": torch.tensor(rng.integers(0, h, n), dtype=torch.float64),
            "tau": torch.tensor(np.sort(rng.uniform(0, 1, n))), "pol": torch.tensor(rng.integers(0, 2, n)),
            "offsets": torch.tensor([0, n // 2, n])}


def _batch(seed=0, h=8, w=8, n=40):
    rng = np.random.default_rng(seed)
    k = torch.tensor([[20.0, 20.0, 3.5, 3.5]] * 2, dtype=torch.float64)
    return {"left": _events(rng, n, h, w), "right": _events(rng, n, h, w), "intrinsics_left": k,
            "intrinsics_right": k.clone(), "baseline_m": torch.tensor([0.1, 0.1], dtype=torch.float64)}


def _outputs(rng, scales=((4, 4), (8, 8))):  # noqa: B008 - a tuple, immutable
    disp = [torch.tensor(rng.uniform(0.3, 0.9, size=(2, 1, h, w)) * w / 8, requires_grad=True) for h, w in scales]
    pose = torch.tensor(rng.normal(scale=0.02, size=(2, 6)), requires_grad=True)
    return {"disparity": disp, "pose": pose}


def test_terms_are_logged_separately_and_weighted():
    rng = np.random.default_rng(1)
    ol, orr, b = _outputs(rng), _outputs(rng), _batch(1)
    out = egodepth_loss(ol, orr, b, 5, backend="torch")
    for t in EGODEPTH_TERMS:
        assert t in out and f"{t}_0" in out and f"{t}_1" in out
        assert out[t].item() == pytest.approx(out[f"{t}_0"].item() + out[f"{t}_1"].item(), rel=1e-12)
    want = out["temporal"] + 1.0 * out["stereo"] + 0.1 * out["consistency"] + 0.2 * out["smoothness"]
    assert out["loss"].item() == pytest.approx(want.item(), rel=1e-12)
    other = egodepth_loss(ol, orr, b, 5, lambda_stereo=0.0, lambda_consistency=0.0, lambda_smooth=0.0,
                          backend="torch")
    assert other["loss"].item() == pytest.approx(out["temporal"].item(), rel=1e-12)
    numba = egodepth_loss(ol, orr, b, 5, backend="numba")
    for k in out:
        assert numba[k].item() == pytest.approx(out[k].item(), rel=1e-9, abs=1e-12)


def test_gradcheck_temporal_term():
    rng = np.random.default_rng(2)
    b = _batch(2)
    e = b["left"]
    disp = torch.tensor(rng.uniform(2.0, 4.0, size=(2, 1, 4, 4)), requires_grad=True)
    pose = torch.tensor(rng.normal(scale=0.02, size=(2, 6)), requires_grad=True)

    def temporal(d, p):
        _, uv = camera_flow_at_events(d, p, e, b["intrinsics_left"], b["baseline_m"], 5, (8, 8))
        return timestamp_loss(e["x"], e["y"], e["tau"], e["pol"], uv[:, 0].contiguous(), uv[:, 1].contiguous(), 8, 8,
                              e["offsets"], backend="torch")

    assert torch.autograd.gradcheck(temporal, (disp, pose))


def test_gradcheck_total():
    rng = np.random.default_rng(3)
    scales = ((2, 4), (4, 8))
    ol, orr, b = _outputs(rng, scales), _outputs(rng, scales), _batch(3, 4, 8, 24)
    inputs = (*ol["disparity"], ol["pose"], *orr["disparity"], orr["pose"])

    def total(dl0, dl1, pl, dr0, dr1, pr):
        return egodepth_loss({"disparity": [dl0, dl1], "pose": pl}, {"disparity": [dr0, dr1], "pose": pr}, b, 5,
                             census_window=3, charbonnier_eps=0.1, backend="torch")["loss"]

    assert torch.autograd.gradcheck(total, inputs, fast_mode=True)


def test_missing_keys():
    rng = np.random.default_rng(4)
    b = _batch(4)
    del b["baseline_m"]
    with pytest.raises(KeyError, match="baseline_m"):
        egodepth_loss(_outputs(rng), _outputs(rng), b, 5)
    with pytest.raises(KeyError, match="'pose'"):
        egodepth_loss({"disparity": []}, _outputs(rng), _batch(4), 5)
    with pytest.raises(ValueError, match="num_bins must be an integer >= 2, got 5.5"):  # (was taken as 5)
        egodepth_loss(_outputs(rng), _outputs(rng), _batch(4), 5.5)


@pytest.fixture(scope="module")
def stereo_pair(tmp_path_factory):
    paths = small_stereo_sequence(tmp_path_factory.mktemp("sim"))
    st = read_camchain(paths["camchain"])
    ds = StereoEventWindowDataset(paths["data"], PinholeCamera.from_calibration(st.left),
                                  PinholeCamera.from_calibration(st.right), num_events=3000, crop=CROP, num_bins=5)
    return collate_stereo_windows([ds[0]])


def _two_steps(pair, weights, seed=0):
    """Loss terms before and after two Adam steps on one stereo pair, optimising
    ``temporal + weights[stereo] stereo + ...`` (a fresh, seeded network)."""
    net = EgoDepthNet(5, base_channels=4, max_disparity_px=float(CROP[1]), seed=seed)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    history = []
    for _ in range(3):
        out = net(torch.cat([pair["left"]["volume"], pair["right"]["volume"]]))
        ol = {"disparity": [d[:1] for d in out["disparity"]], "pose": out["pose"][:1]}
        orr = {"disparity": [d[1:] for d in out["disparity"]], "pose": out["pose"][1:]}
        terms = egodepth_loss(ol, orr, pair, 5, census_window=3, dither_px=1.0, lambda_stereo=weights["stereo"],
                              lambda_consistency=weights["consistency"], lambda_smooth=weights["smoothness"])
        loss = terms["loss"] if weights["temporal"] else terms["loss"] - terms["temporal"]
        history.append({k: float(terms[k].detach()) for k in EGODEPTH_TERMS} | {"loss": float(loss.detach())})
        opt.zero_grad()
        loss.backward()
        opt.step()
    return history[0], history[-1]


def test_two_step_overfit_on_one_stereo_pair_lowers_every_term(stereo_pair):
    """Two steps on the paper's total lower it, and each term trained alone for two steps goes down (under
    the total the terms compete: the stereo term dominates the first steps and the temporal one may rise
    by 0.1 % before falling, so every term's own gradient is checked on its own). With the events'
    sub-pixel dither: on their integer coordinates the timestamp loss jumps at the first motion."""
    paper = {"temporal": 1.0, "stereo": 1.0, "consistency": 0.1, "smoothness": 0.2}
    first, last = _two_steps(stereo_pair, paper)
    assert last["loss"] < first["loss"]
    for term in EGODEPTH_TERMS:
        alone = {t: (1.0 if t == term else 0.0) for t in EGODEPTH_TERMS}
        first, last = _two_steps(stereo_pair, alone)
        assert last[term] < first[term], (term, first, last)


def _shifted_stereo_batch(disparity_px: int, h=32, w=64, n=400, seed=5):
    """A static stereo pair (zero pose): random left events, the right ones ``disparity_px`` to the left."""
    rng = np.random.default_rng(seed)
    x = rng.integers(disparity_px, w, n)
    y = rng.integers(0, h, n)
    tau = torch.tensor(np.sort(rng.uniform(0, 1, n)))
    pol = torch.tensor(rng.integers(0, 2, n))
    cam = {"y": torch.tensor(y, dtype=torch.float64), "tau": tau, "pol": pol, "offsets": torch.tensor([0, n])}
    k = torch.tensor([[30.0, 30.0, w / 2, h / 2]], dtype=torch.float64)
    return {"left": cam | {"x": torch.tensor(x, dtype=torch.float64)},
            "right": cam | {"x": torch.tensor(x - disparity_px, dtype=torch.float64)},
            "intrinsics_left": k, "intrinsics_right": k.clone(), "baseline_m": torch.tensor([0.1], dtype=torch.float64)}


def test_stereo_term_on_the_input_grid_is_lowest_at_the_true_disparity_at_every_scale():
    """stereo_resolution = "input": each scale's disparity is upsampled to the input grid before the census
    comparison, so even the H/8 scale, where 2 px are a quarter of its pixel, is lowest at the truth. On the
    scales' own grids ("scale") the coarsest term is lowest at zero disparity: the bias that made training
    collapse to zero disparity on the simulated drive."""
    true_px = 2
    b = _shifted_stereo_batch(true_px)
    grids = ((4, 8), (8, 16), (16, 32), (32, 64))
    best = {}
    for res in ("input", "scale"):
        losses = {}
        for cand in (0.0, 1.0, 2.0, 3.0, 4.0):
            disp = [torch.full((1, 1, h, w), cand * w / 64, dtype=torch.float64) for h, w in grids]
            out = {"disparity": disp, "pose": torch.zeros(1, 6, dtype=torch.float64)}
            terms = egodepth_loss(out, out, b, 5, census_window=3, stereo_resolution=res, backend="torch")
            losses[cand] = [float(terms[f"stereo_{s}"]) for s in range(len(grids))]
        best[res] = [min(losses, key=lambda c, s=s: losses[c][s]) for s in range(len(grids))]
    assert best["input"] == [float(true_px)] * len(grids)
    assert best["scale"][-1] == float(true_px)  # the finest grid is the input grid
    assert best["scale"][0] == 0.0
    with pytest.raises(ValueError, match="stereo_resolution"):
        egodepth_loss(out, out, b, 5, stereo_resolution="coarse")


def _naive_outside(b, disp, pose, margin):
    """The ``outside`` term written out: the mean over both cameras and reference times 0 and 1 of each
    event's L1 distance beyond ``margin`` px outside the 32 x 64 image."""
    total = 0.0
    for cam in ("left", "right"):
        _, uv = camera_flow_at_events(disp, pose, b[cam], b["intrinsics_left"], b["baseline_m"], 5, (32, 64))
        x, y, tau = b[cam]["x"].numpy(), b[cam]["y"].numpy(), b[cam]["tau"].numpy()
        for ref in (0.0, 1.0):
            xw = x + (ref - tau) * uv[:, 0].numpy()
            yw = y + (ref - tau) * uv[:, 1].numpy()
            total += np.mean(np.maximum(-xw - margin, 0) + np.maximum(xw - 63 - margin, 0)
                             + np.maximum(-yw - margin, 0) + np.maximum(yw - 31 - margin, 0))
    return total / 4


def test_outside_term_measures_how_far_warped_events_leave_the_image():
    """lambda_outside > 0 logs ``outside``: the mean over events, cameras and reference times of the L1
    distance outside the image (0 inside), and adds it to the total with its weight; off by default."""
    b = _shifted_stereo_batch(2)
    grids = ((16, 32), (32, 64))
    disp = [torch.full((1, 1, h, w), 2.0 * w / 64, dtype=torch.float64) for h, w in grids]
    still = {"disparity": disp, "pose": torch.zeros(1, 6, dtype=torch.float64)}
    base = egodepth_loss(still, still, b, 5, census_window=3, backend="torch")
    assert "outside" not in base
    on = egodepth_loss(still, still, b, 5, census_window=3, lambda_outside=2.0, backend="torch")
    assert on["outside"].item() == 0.0 and on["loss"].item() == pytest.approx(base["loss"].item(), rel=1e-12)
    pose = torch.tensor([[0.0, 0.0, 0.0, 0.5, 0.0, 0.0]], dtype=torch.float64)  # sideways: a large flow
    moving = {"disparity": disp, "pose": pose}
    terms = egodepth_loss(moving, moving, b, 5, census_window=3, lambda_outside=2.0, backend="torch")
    naive = _naive_outside(b, disp[-1], pose, 0.0)
    assert terms["outside_1"].item() == pytest.approx(naive, rel=1e-12) and naive > 0.25
    without = egodepth_loss(moving, moving, b, 5, census_window=3, backend="torch")
    assert terms["loss"].item() == pytest.approx(without["loss"].item() + 2.0 * terms["outside"].item(), rel=1e-12)
    with pytest.raises(ValueError, match="lambda_outside"):
        egodepth_loss(moving, moving, b, 5, lambda_outside=-1.0)
    # with a margin only the distance beyond it counts
    for margin in (0.5, 3.0):
        m = egodepth_loss(moving, moving, b, 5, census_window=3, lambda_outside=2.0, outside_margin_px=margin,
                          backend="torch")
        assert m["outside_1"].item() == pytest.approx(_naive_outside(b, disp[-1], pose, margin), rel=1e-12)
        assert m["outside"].item() < terms["outside"].item()
    huge = egodepth_loss(moving, moving, b, 5, census_window=3, lambda_outside=2.0, outside_margin_px=1e3,
                         backend="torch")
    assert huge["outside"].item() == 0.0
    with pytest.raises(ValueError, match="outside_margin_px"):
        egodepth_loss(moving, moving, b, 5, lambda_outside=1.0, outside_margin_px=-1.0)


def test_consistency_uses_each_scales_own_principal_point_offset():
    """cx_offset_px (cx_left - cx_right, input px) enters the consistency term of a scale in that scale's
    pixels, whichever grid the stereo term uses."""
    from learned.stereo_loss import lr_consistency_loss

    rng = np.random.default_rng(7)
    b = _shifted_stereo_batch(2) | {"cx_offset_px": torch.tensor([1.5], dtype=torch.float64)}
    grids = ((8, 16), (32, 64))
    dl = [torch.tensor(rng.uniform(0.5, 2.0, size=(1, 1, h, w))) for h, w in grids]
    dr = [torch.tensor(rng.uniform(0.5, 2.0, size=(1, 1, h, w))) for h, w in grids]
    pose = torch.zeros(1, 6, dtype=torch.float64)
    for res in ("input", "scale"):
        terms = egodepth_loss({"disparity": dl, "pose": pose}, {"disparity": dr, "pose": pose}, b, 5,
                              census_window=3, stereo_resolution=res, backend="torch")
        for s, (_h, w) in enumerate(grids):
            want = lr_consistency_loss(dl[s], dr[s], 1.5 * w / 64).mean()
            assert terms[f"consistency_{s}"].item() == pytest.approx(want.item(), rel=1e-12), (res, s)


def test_disparity_teacher_term_against_a_naive_loop_and_its_gradient():
    from learned.egodepth_geometry import upsample_disparity
    from learned.egodepth_loss import disparity_teacher_loss

    rng = np.random.default_rng(5)
    ol, b = _outputs(rng), _batch(5)
    teacher = torch.tensor(rng.uniform(0.2, 1.2, size=(2, 1, 8, 8)))
    teacher[0, 0, :4] = float("nan")  # no teacher in the top half of sample 0
    b["teacher_disparity"] = teacher
    got = disparity_teacher_loss(ol, b)
    # naive: per scale, per event with a teacher value, |upsampled disparity - teacher| at its pixel
    ev, offs = b["left"], b["left"]["offsets"].tolist()
    per_scale = []
    for d in ol["disparity"]:
        full = upsample_disparity(d, (8, 8)).detach().numpy()
        diffs = []
        for s in range(2):
            for i in range(offs[s], offs[s + 1]):
                x, y = int(ev["x"][i]), int(ev["y"][i])
                t = teacher[s, 0, y, x].item()
                if np.isfinite(t):
                    diffs.append(abs(full[s, 0, y, x] - t))
        per_scale.append(np.mean(diffs))
    assert got.item() == pytest.approx(np.mean(per_scale), rel=1e-12)
    assert len(diffs) < 40  # some events had no teacher
    # float64 gradcheck in the disparities (away from the |.| kink: the teacher is offset from them)
    fine = ol["disparity"][1].detach().clone().requires_grad_(True)
    coarse = ol["disparity"][0].detach()

    def f(d):
        return disparity_teacher_loss({"disparity": [coarse, d], "pose": ol["pose"]}, b)

    assert torch.autograd.gradcheck(f, (fine,), eps=1e-6, atol=1e-6)
    # the teacher's own disparity at every scale gives zero; no teacher anywhere gives zero
    exact = {"disparity": [torch.nan_to_num(teacher, 0.0)], "pose": ol["pose"]}
    assert disparity_teacher_loss(exact, b).item() == 0.0
    assert disparity_teacher_loss(ol, {**b, "teacher_disparity": torch.full_like(teacher, float("nan"))}).item() == 0
    with pytest.raises(KeyError, match="teacher_disparity"):
        disparity_teacher_loss(ol, _batch(5))
    with pytest.raises(ValueError, match="teacher_disparity has shape"):
        disparity_teacher_loss(ol, {**b, "teacher_disparity": teacher[:, :, :4]})


def test_pose_teacher_term_against_numpy_and_its_gradient():
    from learned.egodepth_loss import pose_teacher_loss

    rng = np.random.default_rng(6)
    ol, b = _outputs(rng), _batch(6)
    teacher = torch.tensor(rng.normal(scale=0.3, size=(2, 6)))
    b3 = {**b, "teacher_pose": teacher}
    want = np.linalg.norm(ol["pose"].detach().numpy()[:, 3:] - teacher.numpy()[:, 3:], axis=1).mean()
    assert pose_teacher_loss(ol, b3).item() == pytest.approx(want, rel=1e-9)
    # a sample without a teacher (NaN) is left out; the rotation plays no part
    half = teacher.clone()
    half[1] = float("nan")
    want1 = np.linalg.norm(ol["pose"].detach().numpy()[0, 3:] - teacher.numpy()[0, 3:])
    assert pose_teacher_loss(ol, {**b, "teacher_pose": half}).item() == pytest.approx(want1, rel=1e-9)
    moved = {**ol, "pose": ol["pose"].detach() + torch.tensor([1.0, -2.0, 0.5, 0, 0, 0], dtype=torch.float64)}
    assert pose_teacher_loss(moved, b3).item() == pytest.approx(want, rel=1e-9)
    pose = ol["pose"].detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: pose_teacher_loss({"pose": p}, b3), (pose,), eps=1e-6, atol=1e-6)
    # the teacher's own translation gives (about) zero, with a finite gradient; no teacher gives zero
    exact = teacher.clone().requires_grad_(True)
    at = pose_teacher_loss({"pose": exact}, b3)
    at.backward()
    assert at.item() < 1e-5 and torch.isfinite(exact.grad).all()
    nothing = {**b, "teacher_pose": torch.full_like(teacher, float("nan"))}
    assert pose_teacher_loss(ol, nothing).item() == 0.0
    with pytest.raises(KeyError, match="teacher_pose"):
        pose_teacher_loss(ol, b)
    with pytest.raises(ValueError, match="teacher_pose has shape"):
        pose_teacher_loss(ol, {**b, "teacher_pose": teacher[:, :3]})


def _composed_terms(ol, orr, b, nb, size, res):
    """The per-scale terms of egodepth_loss written out from the module docstring with its defaults (census
    window 7, beta 0.1, Charbonnier eps 1e-3, count images at tau 0.5, smoothness eps 1e-3 normalised), each
    camera through its own intrinsics."""
    from learned.egodepth_geometry import upsample_disparity
    from learned.losses import charbonnier_smoothness_torch
    from learned.stereo_loss import (
        event_count_image,
        lr_consistency_loss,
        soft_census_transform_torch,
        stereo_census_loss,
    )

    cx_off = float(b["cx_offset_px"])
    terms = []
    for dl, dr in zip(ol["disparity"], orr["disparity"], strict=True):
        h, w = (size if res == "input" else tuple(dl.shape[2:]))
        sdl, sdr = (upsample_disparity(dl, size), upsample_disparity(dr, size)) if res == "input" else (dl, dr)
        temporal, census = 0.0, {}
        for cam, d, out in (("left", dl, ol), ("right", dr, orr)):
            e = b[cam]
            _, uv = camera_flow_at_events(d, out["pose"], e, b[f"intrinsics_{cam}"], b["baseline_m"], nb, size)
            u, v = uv[:, 0].contiguous(), uv[:, 1].contiguous()
            temporal = temporal + timestamp_loss(e["x"], e["y"], e["tau"], e["pol"], u, v, size[0], size[1],
                                                 e["offsets"], backend="torch")
            xs = (e["x"] + (0.5 - e["tau"]) * u + 0.5) * (w / size[1]) - 0.5
            ys = (e["y"] + (0.5 - e["tau"]) * v + 0.5) * (h / size[0]) - 0.5
            census[cam] = soft_census_transform_torch(event_count_image(xs, ys, e["offsets"], h, w), 7, 0.1)
        terms.append({
            "temporal": temporal.item(),
            "stereo": stereo_census_loss(census["left"], census["right"], sdl, sdr, 1e-3,
                                         cx_off * w / size[1]).mean().item(),
            "consistency": lr_consistency_loss(dl, dr, cx_off * dl.shape[3] / size[1]).mean().item(),
            "smoothness": charbonnier_smoothness_torch(torch.cat([dl, dr], 1), 1e-3, True).mean().item(),
        })
    return terms


def test_terms_equal_their_definitions_with_the_documented_defaults():
    """Every per-scale term against its definition composed from the pieces (kills: a census window or
    stereo_tau_ref default other than the documented 7 and 0.5, the right camera warped through the left
    intrinsics, the scale grid's pixel-centre mapping without its half pixel or with x's ratio for y, the
    principal-point offset left in input px on a coarse grid), and the total as the paper's weights."""
    rng = np.random.default_rng(11)
    h, w = 12, 16
    b = _batch(11, h, w, n=160)
    b["intrinsics_right"] = torch.tensor([[24.0, 21.0, 6.0, 5.0]] * 2, dtype=torch.float64)  # not the left's
    b["cx_offset_px"] = torch.tensor(1.5, dtype=torch.float64)
    scales = ((3, 8), (6, 4), (12, 16))  # ratios differ between x and y
    ol, orr = _outputs(rng, scales), _outputs(rng, scales)
    for out in (ol, orr):
        out["pose"] = torch.tensor(rng.normal(scale=0.05, size=(2, 6)))
    for res in ("input", "scale"):
        got = egodepth_loss(ol, orr, b, 5, stereo_resolution=res, backend="torch")
        want = _composed_terms(ol, orr, b, 5, (h, w), res)
        for s, terms in enumerate(want):
            for t, value in terms.items():
                assert got[f"{t}_{s}"].item() == pytest.approx(value, rel=1e-10), (res, s, t)
        total = sum(x["temporal"] + x["stereo"] + 0.1 * x["consistency"] + 0.2 * x["smoothness"] for x in want)
        assert got["loss"].item() == pytest.approx(total, rel=1e-10)


def test_dither_moves_each_axis_by_its_own_seeded_draws():
    """dither_px: event i of a camera is moved by the i-th of the seeded uniform draws in [-d/2, d/2) of each axis
    (x the first row of ``torch.rand(2, n)``, y the second): the loss equals the undithered loss of the events
    moved so (mutant: y moved by x's draws)."""
    rng = np.random.default_rng(12)
    b = _batch(12, 12, 16, n=120)
    scales = ((6, 8), (12, 16))
    ol, orr = _outputs(rng, scales), _outputs(rng, scales)
    got = egodepth_loss(ol, orr, b, 5, census_window=3, dither_px=0.6, dither_seed=3, backend="torch")
    moved = dict(b)
    for cam in ("left", "right"):
        e = dict(b[cam])
        n = e["x"].shape[0]
        draws = (torch.rand(2, n, generator=torch.Generator().manual_seed(3), dtype=torch.float64) - 0.5) * 0.6
        e["x"], e["y"] = e["x"] + draws[0], e["y"] + draws[1]
        moved[cam] = e
    want = egodepth_loss(ol, orr, moved, 5, census_window=3, backend="torch")
    plain = egodepth_loss(ol, orr, b, 5, census_window=3, backend="torch")
    for k in want:
        assert got[k].item() == pytest.approx(want[k].item(), rel=1e-12), k
    assert got["temporal"].item() != pytest.approx(plain["temporal"].item(), rel=1e-6)


def test_outside_term_counts_events_warped_above_and_below_the_image():
    """The ``outside`` term's rows: a vertical motion of the 32 x 64 pair moves events past the top and bottom
    rows, each counted by its distance beyond row 0 or row 31 (mutant: beyond the width's last column, 63,
    which the sideways motion of the test above cannot see)."""
    b = _shifted_stereo_batch(2)
    grids = ((16, 32), (32, 64))
    disp = [torch.full((1, 1, h, w), 2.0 * w / 64, dtype=torch.float64) for h, w in grids]
    pose = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.5, 0.0]], dtype=torch.float64)
    moving = {"disparity": disp, "pose": pose}
    terms = egodepth_loss(moving, moving, b, 5, census_window=3, lambda_outside=1.0, backend="torch")
    naive = _naive_outside(b, disp[-1], pose, 0.0)
    assert terms["outside_1"].item() == pytest.approx(naive, rel=1e-12) and naive > 0.25


def test_disparity_teacher_term_reads_the_rows_of_a_crop_taller_than_wide():
    """The events' rows index the teacher's height (mutant: clamped to the width, which a square or wide crop
    cannot tell apart)."""
    from learned.egodepth_loss import disparity_teacher_loss

    rng = np.random.default_rng(13)
    h, w, n = 12, 6, 50
    b = {"left": _events(rng, n, h, w)}
    disp = torch.tensor(rng.uniform(0.5, 2.0, size=(2, 1, h, w)))
    teacher = torch.tensor(rng.uniform(0.2, 1.2, size=(2, 1, h, w)))
    got = disparity_teacher_loss({"disparity": [disp]}, b | {"teacher_disparity": teacher})
    ev, offs = b["left"], b["left"]["offsets"].tolist()
    diffs = [abs(disp[s, 0, int(ev["y"][i]), int(ev["x"][i])] - teacher[s, 0, int(ev["y"][i]), int(ev["x"][i])])
             for s in range(2) for i in range(offs[s], offs[s + 1])]
    assert max(int(y) for y in ev["y"]) > w - 1  # rows past the width's last index
    assert got.item() == pytest.approx(float(np.mean(diffs)), rel=1e-12)
