"""learned.egodepth_network: shapes, the sigmoid-by-width disparity, the pose head on the shared encoder,
seeded init, gradients; FlowNet's pieces reused, not copied."""

from __future__ import annotations

import pytest
import torch

from learned.egodepth_network import EgoDepthNet
from learned.network import FlowNet, _DecoderStage, _ResidualBlock, count_parameters


def _vol(n=2, h=64, w=96, seed=0):
    return torch.randn(n, 5, h, w, generator=torch.Generator().manual_seed(seed))


def test_shapes_and_disparity_range():
    net = EgoDepthNet(5, base_channels=4, max_disparity_px=96.0)
    out = net(_vol())
    assert [tuple(d.shape) for d in out["disparity"]] == [(2, 1, 8, 12), (2, 1, 16, 24), (2, 1, 32, 48),
                                                           (2, 1, 64, 96)]
    assert out["pose"].shape == (2, 6)
    for d in out["disparity"]:
        top = 96.0 * d.shape[3] / 96
        assert bool((d > 0).all()) and bool((d < top).all())
    # initial disparity: 1 % of the width at every scale (the heads' biases), up to the random features
    fine = out["disparity"][-1]
    assert 0.3 < fine.mean().item() < 3.0


def test_disparity_units_fixed_by_the_architecture():
    """A wider input keeps the disparity's px scale (the sigmoid times max_disparity_px, not the input width)."""
    net = EgoDepthNet(5, base_channels=4, max_disparity_px=64.0)
    with torch.no_grad():
        for stage in net.decoder:
            stage.flow.weight.zero_()
            stage.flow.bias.zero_()  # sigmoid = 0.5 everywhere
        a = net(_vol(1, 32, 64))["disparity"][-1]
        b = net(_vol(1, 32, 128))["disparity"][-1]
    assert torch.allclose(a, torch.full_like(a, 32.0)) and torch.allclose(b, torch.full_like(b, 32.0))


def test_reuses_flownet_blocks_and_pose_head_reduces_16_to_1():
    net = EgoDepthNet(9, width="quarter")
    assert isinstance(net, FlowNet)
    assert all(isinstance(s, _DecoderStage) and s.flow.out_channels == 1 for s in net.decoder)
    assert all(isinstance(b, _ResidualBlock) for b in net.residual)
    x = torch.zeros(1, 8 * 16, 16, 16)
    sizes = []
    for conv in net.pose:
        x = conv(x)
        sizes.append(tuple(x.shape[1:]))
    assert sizes == [(64, 8, 8), (64, 4, 4), (64, 2, 2), (6, 1, 1)]
    flow = FlowNet(9, width="quarter")
    # the same encoder / residual shapes as the flow network
    for (ka, a), (kb, b) in zip(net.encoder.state_dict().items(), flow.encoder.state_dict().items(), strict=True):
        assert ka == kb and a.shape == b.shape
    assert count_parameters(net) > count_parameters(flow) - 100_000


def test_pose_depends_on_the_shared_encoder_and_gradients_reach_everything():
    net = EgoDepthNet(5, base_channels=4)
    out = net(_vol(1, 32, 32))
    (out["pose"].sum() + sum(d.sum() for d in out["disparity"])).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []
    net.zero_grad()
    net(_vol(1, 32, 32))["pose"].sum().backward()
    assert net.encoder[0].weight.grad.abs().sum() > 0  # the pose head is on the encoder
    assert net.decoder[0].conv.weight.grad is None  # and not on the decoder


def test_seeded_init_and_bad_arguments():
    a = EgoDepthNet(5, base_channels=4, seed=3).state_dict()
    b = EgoDepthNet(5, base_channels=4, seed=3).state_dict()
    c = EgoDepthNet(5, base_channels=4, seed=4).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)
    assert any(k.startswith("pose.") for k in a)
    with pytest.raises(ValueError, match="init_disparity_fraction"):
        EgoDepthNet(5, base_channels=4, init_disparity_fraction=1.0)
    with pytest.raises(ValueError, match="max_disparity_px"):
        EgoDepthNet(5, base_channels=4, max_disparity_px=0)
    with pytest.raises(ValueError, match="multiple of 16"):
        EgoDepthNet(5, base_channels=4)(torch.zeros(1, 5, 20, 32))
    for bad in (8.5, "8", True, 0):  # (int() took 8.5 as 8)
        with pytest.raises(ValueError, match=rf"^pose_channels must be an integer >= 1 or None, got {bad!r}$"):
            EgoDepthNet(5, base_channels=4, pose_channels=bad)
    assert EgoDepthNet(5, base_channels=4, pose_channels=8).pose[0].out_channels == 8
    assert EgoDepthNet(5, width="quarter").pose[0].out_channels == 64  # (4 c by default)
    for name, bad in (("init_disparity_fraction", "0.5"), ("init_disparity_fraction", float("nan")),
                      ("rotation_scale", True), ("translation_scale", float("inf")), ("max_disparity_px", "256")):
        with pytest.raises(ValueError, match=rf"^{name} must be a (finite )?number"):  # (float() took text, True)
            EgoDepthNet(5, base_channels=4, **{name: bad})


def test_building_the_network_leaves_the_global_rng_as_it_was():
    """As FlowNet: neither the shared layers nor the pose head advance torch's global RNG (the weights come from
    the seed alone)."""
    torch.manual_seed(5)
    want = torch.rand(4)
    torch.manual_seed(5)
    a = EgoDepthNet(5, base_channels=4, seed=3).state_dict()
    assert torch.equal(torch.rand(4), want)
    torch.manual_seed(6)
    b = EgoDepthNet(5, base_channels=4, seed=3).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
