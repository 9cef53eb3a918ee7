"""Table 1 autoencoder and the Basic / Siamese wrappers: parameter counts, gradients, shapes, bounds, errors."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from models.autoencoder import CONV0_INIT_BIAS, Autoencoder, AutoencoderConfig
from models.losses import LossConfig, stereo_loss
from models.stereo import StereoNet, StereoNetConfig, StereoOutput, num_params

# Exact counts (convs feeding BN have no bias; BN affine = 2 per channel; conv0 = 3*9 + 1).
PARAMS_WIDTH_1 = 31_797_154
PARAMS_WIDTH_025 = 1_991_170

TABLE1 = (
    [f"conv{b}_{i}" for b, n in ((1, 2), (2, 2), (3, 3), (4, 3), (5, 3)) for i in range(1, n + 1)]
    + ["conv6", "conv0"]
    + [f"pool{i}" for i in range(1, 6)]
    + [f"unpool{i}" for i in range(1, 6)]
    + [f"deconv{b}_{i}" for b, n in ((5, 3), (4, 3), (3, 3), (2, 2), (1, 2)) for i in range(1, n + 1)]
)


def _tiny(arch="siamese", width=0.125, max_disp=0.3, seed=0) -> StereoNet:
    torch.manual_seed(seed)
    return StereoNet(StereoNetConfig(arch=arch, width=width, max_disp=max_disp))


def test_param_count_width_1_matches_paper():
    n = num_params(Autoencoder(AutoencoderConfig(width=1.0)))
    assert n == PARAMS_WIDTH_1
    assert abs(n - 31_800_000) / 31_800_000 < 0.005  # paper: "approximately 31,800,000"
    # Siamese shares one set of weights: same count as Basic.
    assert num_params(StereoNet(StereoNetConfig("siamese"))) == num_params(StereoNet(StereoNetConfig("basic"))) == n


def test_param_count_and_channels_width_quarter():
    ae = Autoencoder(AutoencoderConfig(width=0.25))
    assert num_params(ae) == PARAMS_WIDTH_025
    assert (ae.conv1_1.conv.in_channels, ae.conv1_1.conv.out_channels) == (3, 16)
    assert ae.conv2_1.conv.out_channels == 32 and ae.conv3_1.conv.out_channels == 64
    assert ae.conv6.conv.out_channels == 128 and ae.deconv4_3.conv.out_channels == 64
    assert (ae.deconv1_2.conv.in_channels, ae.deconv1_2.conv.out_channels) == (16, 3)
    assert (ae.conv0.in_channels, ae.conv0.out_channels) == (3, 1)
    # very narrow models keep at least one channel
    assert Autoencoder(AutoencoderConfig(width=0.001)).conv1_1.conv.out_channels == 1


def test_layer_names_follow_table_1():
    names = dict(Autoencoder(AutoencoderConfig(width=0.125)).named_children())
    assert set(TABLE1) == set(names)
    for name in TABLE1:
        if name.startswith(("conv", "deconv")) and name != "conv0":
            assert isinstance(names[name][1], torch.nn.BatchNorm2d) and isinstance(names[name][2], torch.nn.ReLU)


def test_every_parameter_gets_a_gradient_and_no_nan():
    net = _tiny("siamese")
    torch.manual_seed(1)
    left, right = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    out = net(left, right)
    terms = stereo_loss(left, right, out, LossConfig.paper(), "siamese")
    assert torch.isfinite(terms.total)
    terms.total.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("max_disp", [0.3, 0.1])
def test_output_shape_and_bounded_range(max_disp):
    torch.manual_seed(0)
    ae = Autoencoder(AutoencoderConfig(width=0.125, max_disp=max_disp))
    x = torch.rand(3, 3, 32, 96)
    d = ae(x)
    assert d.shape == (3, 1, 32, 96) and d.dtype == torch.float32
    bound = max_disp * 96
    assert (d > 0).all() and (d < bound).all()
    # initial disparity is small and nearly constant: sigmoid(conv0 bias) * bound
    init = torch.sigmoid(torch.tensor(CONV0_INIT_BIAS)).item() * bound
    assert d.mean().item() == pytest.approx(init, rel=0.2)
    # saturating conv0 reaches exactly the documented bounds
    with torch.no_grad():
        ae.conv0.bias.fill_(100.0)
        assert torch.allclose(ae(x), torch.full_like(d, bound))
        ae.conv0.bias.fill_(-100.0)
        assert ae(x).max().item() < 1e-30


@pytest.mark.parametrize("shape", [(1, 3, 48, 64), (1, 3, 32, 40), (1, 1, 32, 32), (3, 32, 32), (1, 3, 0, 32)])
def test_rejects_bad_input_shapes(shape):
    ae = Autoencoder(AutoencoderConfig(width=0.125))
    with pytest.raises(ValueError, match=r"\(" + ", ".join(map(str, shape))):
        ae(torch.rand(shape))


def test_stereo_rejects_mismatched_pair():
    net = _tiny()
    with pytest.raises(ValueError, match="differ in shape"):
        net(torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 32))


def test_config_validation_and_round_trip():
    for bad in (dict(arch="mono"), dict(width=0), dict(max_disp=0.0), dict(max_disp=1.5)):
        with pytest.raises(ValueError):
            StereoNetConfig(**bad)
    cfg = StereoNetConfig(arch="basic", width=0.25, max_disp=0.2)
    assert StereoNetConfig(**dataclasses.asdict(cfg)) == cfg
    assert StereoNet(cfg).autoencoder.cfg == AutoencoderConfig(width=0.25, max_disp=0.2)


def test_siamese_applies_the_same_weights_to_both_views():
    net = _tiny("siamese").eval()
    torch.manual_seed(2)
    left, right = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    with torch.no_grad():
        out = net(left, right)
        assert isinstance(out, StereoOutput)
        torch.testing.assert_close(out.disp_left, net.autoencoder(left))
        torch.testing.assert_close(out.disp_right, net.autoencoder(right))
    p = net.predict(left, right)
    torch.testing.assert_close(p.disp_right, out.disp_right)
    assert not p.disp_left.requires_grad


def test_basic_forward_has_no_right_map_and_predict_mirrors():
    net = _tiny("basic").eval()
    torch.manual_seed(3)
    left, right = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    out = net(left, right)
    assert out.disp_right is None and out.disp_left.shape == (2, 1, 32, 64)
    p = net.predict(left, right)
    with torch.no_grad():
        torch.testing.assert_close(p.disp_left, net.autoencoder(left))
        torch.testing.assert_close(p.disp_right, net.autoencoder(right.flip(-1)).flip(-1))
        # a right view that is the mirrored left view gets the mirrored left disparity
        q = net.predict(left, left.flip(-1))
    torch.testing.assert_close(q.disp_right, q.disp_left.flip(-1))
    # mirroring really matters: un-mirrored D_r differs
    assert not torch.allclose(p.disp_right, net.autoencoder(right).detach(), atol=1e-3)


def test_channels_last_bf16_autocast_close_to_fp32():
    net = _tiny("siamese", width=0.25).eval()
    torch.manual_seed(4)
    left, right = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    with torch.no_grad():
        ref = net.predict(left, right)
    net.to_channels_last()
    cl = [t.contiguous(memory_format=torch.channels_last) for t in (left, right)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fast = net.predict(*cl)
    assert fast.disp_left.dtype == torch.float32
    for a, b in ((ref.disp_left, fast.disp_left), (ref.disp_right, fast.disp_right)):
        assert (a - b).abs().max().item() < 0.02 * 0.3 * 64  # within 2% of the disparity range
