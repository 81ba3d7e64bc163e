"""learned.network.FlowNet: shapes, parameter counts, seeded init, channels_last, input checks."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from learned.network import WIDTHS, FlowNet, count_parameters

# exact counts at num_bins = 9; ../shared/DESIGN.md: 14.1 M, 3.5 M, 0.89 M
COUNTS = {"full": 14_132_584, "half": 3_536_568, "quarter": 885_856}
DESIGN_M = {"full": 14.1, "half": 3.5, "quarter": 0.89}


@pytest.mark.parametrize("width", sorted(WIDTHS))
def test_parameter_counts(width):
    n = count_parameters(FlowNet(num_bins=9, width=width))
    assert n == COUNTS[width]
    assert abs(n / 1e6 - DESIGN_M[width]) / DESIGN_M[width] < 0.02
    assert count_parameters(FlowNet(9, base_channels=WIDTHS[width])) == n


@pytest.mark.parametrize("size", [(256, 256), (48, 80)])
def test_output_shapes(size):
    h, w = size
    net = FlowNet(num_bins=5, base_channels=4, seed=0)
    with torch.no_grad():
        flows = net(torch.randn(2, 5, h, w, generator=torch.Generator().manual_seed(0)))
    assert [tuple(f.shape) for f in flows] == [(2, 2, h // s, w // s) for s in (8, 4, 2, 1)]
    assert all(f.dtype == torch.float32 and torch.isfinite(f).all() for f in flows)


def test_seeded_init_is_deterministic():
    a = FlowNet(9, base_channels=4, seed=3).state_dict()
    b = FlowNet(9, base_channels=4, seed=3).state_dict()
    c = FlowNet(9, base_channels=4, seed=4).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)
    torch.manual_seed(0)
    d = FlowNet(9, base_channels=4, seed=3).state_dict()
    torch.manual_seed(1)
    e = FlowNet(9, base_channels=4, seed=3).state_dict()
    assert all(torch.equal(d[k], e[k]) for k in d)  # the global RNG plays no part


def test_channels_last_matches_default():
    net = FlowNet(3, base_channels=4, seed=1)
    x = torch.randn(1, 3, 32, 48, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = net(x)
        net_cl = net.to(memory_format=torch.channels_last)
        got = net_cl(x.contiguous(memory_format=torch.channels_last))
    for a, b in zip(want, got, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_tanh_head_is_bounded():
    net = FlowNet(3, base_channels=4, max_flow_px_per_bin=0.01, seed=0)
    with torch.no_grad():
        flows = net(100 * torch.randn(1, 3, 16, 16, generator=torch.Generator().manual_seed(0)))
    assert all(f.abs().max() <= 0.01 + 1e-7 for f in flows)


def test_gradient_reaches_every_parameter():
    net = FlowNet(3, base_channels=4, seed=0)
    flows = net(torch.randn(1, 3, 16, 32, generator=torch.Generator().manual_seed(2)))
    sum(f.square().mean() for f in flows).backward()
    assert all(p.grad is not None for p in net.parameters())


def test_bad_inputs():
    net = FlowNet(9, base_channels=4)
    with pytest.raises(ValueError, match="multiple of 16"):
        net(torch.zeros(1, 9, 40, 48))
    with pytest.raises(ValueError, match="multiple of 16"):
        net(torch.zeros(1, 9, 32, 50))
    with pytest.raises(ValueError, match="4 channels.*num_bins=9"):
        net(torch.zeros(1, 4, 32, 32))
    with pytest.raises(ValueError, match=r"\(N, B, H, W\)"):
        net(torch.zeros(9, 32, 32))
    with pytest.raises(ValueError, match="width must be one of"):
        FlowNet(width="tiny")
    with pytest.raises(ValueError, match="base_channels"):
        FlowNet(base_channels=3)
    with pytest.raises(ValueError, match="seed"):
        FlowNet(base_channels=4, seed=-1)


def test_numpy_sizes_are_taken_as_python_numbers():
    """A numpy integer or float is a number like a Python one (np.bool_ is not): the checks that replaced int()
    and float() accept it, and the network keeps Python ints."""
    from learned.egodepth_network import EgoDepthNet

    net = FlowNet(num_bins=np.int64(5), base_channels=np.int32(4), num_residual=np.int64(1),
                  max_flow_px_per_bin=np.float32(2.0))
    assert type(net.num_bins) is int and type(net.base_channels) is int and net.max_flow_px_per_bin == 2.0
    assert net.encoder[0].in_channels == 5 and len(net.residual) == 1
    ego = EgoDepthNet(np.int64(5), 4, pose_channels=np.int64(8), max_disparity_px=np.float64(64.0))
    assert type(ego.pose_channels) is int and ego.pose_channels == 8 and ego.max_disparity_px == 64.0
    with pytest.raises(ValueError, match=r"^num_bins must be an integer >= 1, got np.True_$"):
        FlowNet(num_bins=np.bool_(True))
    with pytest.raises(ValueError, match=r"^num_bins must be an integer >= 1, got np.float64\(9.0\)$"):
        FlowNet(num_bins=np.float64(9.0))


@pytest.mark.parametrize("name, value", [("num_bins", 9.5), ("num_bins", "9"), ("num_bins", True), ("num_bins", 0),
                                         ("base_channels", 16.0), ("base_channels", "16"), ("base_channels", 15),
                                         ("num_residual", 2.5), ("num_residual", False), ("num_residual", -1)])
def test_a_size_that_is_not_a_whole_number_is_refused_not_rounded(name, value):
    """The sizes went through int(): FlowNet(num_bins=9.5) built the 9-bin network, the text "9" one too, and
    build_model (a checkpoint's arch) and build_egodepth_model did the same."""
    from learned.egodepth_network import EgoDepthNet
    from learned.train import build_model
    from learned.train_egodepth import build_egodepth_model

    sizes = {"num_bins": 9, "base_channels": 4, "num_residual": 1, name: value}
    with pytest.raises(ValueError, match=rf"^{name} must be an (even )?integer >= \d, got {value!r}$"):
        FlowNet(**sizes)
    with pytest.raises(ValueError, match=rf"^{name} must be an (even )?integer >= \d, got {value!r}$"):
        EgoDepthNet(**sizes)
    with pytest.raises(ValueError, match=rf"^{name} must be"):
        build_model({**sizes, "max_flow_px_per_bin": None})
    with pytest.raises(ValueError, match=rf"^{name} must be"):
        build_egodepth_model({**sizes, "max_disparity_px": 64.0, "init_disparity_fraction": 0.01,
                              "rotation_scale": 0.01, "translation_scale": 0.1})


def test_whole_sizes_build_as_before():
    net = FlowNet(num_bins=5, base_channels=4, num_residual=0)
    assert (net.num_bins, net.base_channels, len(net.residual)) == (5, 4, 0)
    assert FlowNet(5, width="quarter").base_channels == 16


@pytest.mark.parametrize("value", ["1.5", True, float("inf"), float("nan"), 0, -1.0])
def test_max_flow_px_per_bin_is_a_finite_positive_number(value):
    """It went through float(): the text "1.5" and True were taken, and inf gave NaN flows (inf * tanh(x / inf))."""
    with pytest.raises(ValueError, match=rf"^max_flow_px_per_bin must be a finite number > 0 or None, got "
                                         rf"{re.escape(repr(value))}$"):
        FlowNet(3, base_channels=4, max_flow_px_per_bin=value)
    assert FlowNet(3, base_channels=4, max_flow_px_per_bin=2).max_flow_px_per_bin == 2.0


def test_building_a_network_leaves_the_global_rng_as_it_was():
    """The layers' default init draws from torch's global RNG; the network (seeded from its own generator)
    must not advance it: a torch.rand after building it draws what it would have drawn without it."""
    torch.manual_seed(5)
    want = torch.rand(4)
    torch.manual_seed(5)
    FlowNet(9, base_channels=4, seed=3)
    assert torch.equal(torch.rand(4), want)
