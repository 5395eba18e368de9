"""ResPEL: the PEL equation, the architecture, voting, losses, sizes, invariance, overfitting."""

import numpy as np
import pytest
import torch

from handbench.errors import HandbenchError
from handbench.estimators import NotFittedError
from handbench.estimators import respel as R
from handbench.estimators import respel_nn as NN
from handbench.estimators.respel import ResPEL, pel_parameter_count
from handbench.preprocess.bins import BinCodec
from handbench.testing import check_estimator, make_fake_pointset

torch.set_num_threads(1)


def tiny(**kw):
    base = {
        "width": 16,
        "epochs": 2,
        "batch_size": 4,
        "train_points": (32,),
        "augment": False,
        "device": "cpu",
    }
    return ResPEL.from_preset("tiny", **{**base, **kw})


def build(version="regression", width=16, joints=21, **kw):
    torch.manual_seed(0)
    return tiny(version=version, width=width, **kw)._build_network(joints)


# --- the PEL layer --------------------------------------------------------------------------------
def test_pel_matches_equation_2_by_hand():
    pel = NN.PEL(2, 3)
    with torch.no_grad():
        pel.weight.copy_(torch.tensor([[1.0, 0.0, -1.0], [0.5, 2.0, 0.0]]))
        pel.bias.copy_(torch.tensor([0.1, -0.2, 0.0]))
        pel.own.copy_(torch.tensor([2.0, -1.0]))  # Lambda
        pel.pooled.copy_(torch.tensor([0.5, 1.0]))  # Gamma
    x = torch.tensor([[[1.0, 2.0], [3.0, -1.0]]])  # (B=1, N=2, K_in=2); x_max = (3, 2)
    # Point 0: x*Lambda + x_max*Gamma = (2 + 1.5, -2 + 2) = (3.5, 0)
    #   @ W = (3.5, 0, -3.5); + beta = (3.6, -0.2, -3.5)
    # Point 1: (6 + 1.5, 1 + 2) = (7.5, 3) @ W = (9, 6, -7.5); + beta = (9.1, 5.8, -7.5)
    expected = torch.sigmoid(torch.tensor([[[3.6, -0.2, -3.5], [9.1, 5.8, -7.5]]]))
    torch.testing.assert_close(pel(x), expected)


@pytest.mark.parametrize("k_in, k_out", [(3, 600), (600, 600), (7, 5)])
def test_pel_parameter_count_is_the_papers(k_in, k_out):
    pel = NN.PEL(k_in, k_out)
    n = sum(p.numel() for p in pel.parameters())
    assert n == pel_parameter_count(k_in, k_out) == k_out + (k_out + 2) * k_in


# --- the architecture -----------------------------------------------------------------------------
def test_backbone_has_27_pels_with_bn_and_a_shortcut_every_3():
    net = build(width=16)
    pels = [m for m in net.modules() if isinstance(m, NN.PEL)]
    bns = [m for m in net.modules() if isinstance(m, NN.PointBatchNorm)]
    units = [m for m in net.modules() if isinstance(m, NN.ResidualUnit)]
    assert len(pels) == 27 and len(bns) == 27
    assert len(net.blocks) == 3 and all(len(b) == 3 for b in net.blocks)
    assert len(units) == 9
    for unit in units:
        kinds = [type(m) for m in unit.body]
        assert kinds == [NN.PEL, NN.PointBatchNorm] * 3  # BN after each PEL
    assert pels[0].weight.shape == (3, 16)  # first layer 3 -> K
    assert isinstance(units[0].shortcut, torch.nn.Linear)  # projection where widths differ
    assert all(isinstance(u.shortcut, torch.nn.Identity) for u in units[1:])


def test_residual_unit_is_x_plus_f_without_activation():
    unit = NN.ResidualUnit(4, 4).eval()
    x = torch.randn(2, 5, 4)
    torch.testing.assert_close(unit(x), x + unit.body(x))


@pytest.mark.parametrize("version", ["regression", "detection"])
@pytest.mark.parametrize("width, joints, hidden", [(8, 21, 0), (16, 14, 0), (12, 36, 10)])
def test_count_parameters_equals_the_built_network(version, width, joints, hidden):
    net = build(version, width=width, joints=joints, head_hidden=hidden)
    built = sum(p.numel() for p in net.parameters())
    params = {"version": version, "width": width, "head_hidden": hidden}
    assert ResPEL.count_parameters(joints, **params) == built


def test_paper_sizes_match_the_reported_model_sizes():
    # 38 MB / 44 MB of float32 ~ 9.49 M / 10.98 M parameters (NYU, 14 joints, B = 60).
    reg = ResPEL.count_parameters(14, **ResPEL.presets["paper"])
    det = ResPEL.count_parameters(14, **ResPEL.presets["paper-detection"])
    assert abs(reg - 9.49e6) / 9.49e6 < 0.01 and abs(det - 10.98e6) / 10.98e6 < 0.01
    assert round(reg * 4 / 1e6) == 38 and round(det * 4 / 1e6) == 44  # MB of float32
    # One real build of the paper size, on the meta device (no memory, no compute).
    with torch.device("meta"):
        net = ResPEL.from_preset("paper-detection")._build_network(14)
    assert sum(p.numel() for p in net.parameters()) == det


# --- voting, decoding, losses ---------------------------------------------------------------------
def test_regression_vote_is_the_importance_weighted_mean():
    net = build("regression", width=8).eval()
    x = torch.randn(2, 10, 3)
    out = net(x)
    feats = net.blocks(x)
    g = net.importance(feats)
    y_hat = net.radius * (2 * net.per_point(feats) - 1)  # sigmoid (0, 1) -> (-r, r)
    expected = (g * y_hat).sum(1) / g.sum(1)
    torch.testing.assert_close(out["vector"], expected)
    torch.testing.assert_close(out["importance"], g)
    assert out["joints"].shape == (2, 21, 3)
    torch.testing.assert_close(out["joints"].reshape(2, -1), out["vector"])


def test_detection_vote_and_decode():
    net = build("detection", width=8, num_bins=12).eval()
    x = torch.randn(2, 9, 3)
    torch.set_grad_enabled(False)
    try:
        out = net(x)
        feats = net.blocks(x)
        g = net.importance(feats)
    finally:
        torch.set_grad_enabled(True)
    with torch.no_grad():
        d_hat = net.per_point(feats).reshape(2, 9, 63, 12)
        dist = (g[..., None] * d_hat).sum(1) / g.sum(1)[..., None]
    torch.testing.assert_close(out["distribution"], dist)
    codec = BinCodec(num_bins=12, radius=1.0)
    np.testing.assert_allclose(out["vector"].numpy(), codec.decode(dist.numpy()), atol=1e-5)


def test_torch_decode_equals_bincodec_decode():
    rng = np.random.default_rng(0)
    for bins, radius in [(60, 1.0), (7, 0.5), (2, 3.0)]:
        dist = rng.uniform(0, 1, size=(4, 5, bins))
        got = NN.decode_bins(torch.from_numpy(dist), radius).numpy()
        np.testing.assert_allclose(
            got, BinCodec(num_bins=bins, radius=radius).decode(dist), rtol=1e-12, atol=1e-12
        )
    # A one-hot distribution decodes to its bin centre, y = (b - 0.5) dd - r.
    one_hot = torch.zeros(60, dtype=torch.float64)
    one_hot[29] = 1  # b = 30
    assert float(NN.decode_bins(one_hot, 1.0)) == pytest.approx((30 - 0.5) * (2 / 60) - 1)


def test_chunked_detection_vote_equals_the_full_one(monkeypatch):
    net = build("detection", width=8, num_bins=10).eval()
    x = torch.randn(3, 50, 3)
    with torch.no_grad():
        full = net(x)["vector"]
        monkeypatch.setattr(R, "DETECTION_CHUNK_ELEMENTS", 3 * 7 * 63 * 10)  # 7 points a chunk
        chunked = net(x)["vector"]
    torch.testing.assert_close(chunked, full, rtol=1e-5, atol=1e-6)


def test_regression_loss_is_half_the_squared_error():
    est = tiny()
    outputs = {"vector": torch.tensor([[0.0, 1.0], [2.0, 2.0]])}
    targets = {"vector": torch.tensor([[1.0, 1.0], [0.0, 0.0]])}
    # frame 0: 0.5 * 1 = 0.5; frame 1: 0.5 * 8 = 4; mean 2.25
    assert float(est._loss(outputs, targets)) == pytest.approx(2.25)


def test_detection_loss_is_bce_with_eps():
    est = tiny(version="detection")
    d = torch.tensor([[[0.9, 0.2, 0.0]]])
    t = torch.tensor([[[1.0, 0.0, 0.0]]])
    eps = R.BCE_EPS
    expected = -(np.log(0.9 + eps) + np.log(1 - 0.2 + eps) + np.log(1 - 0.0 + eps))
    loss = est._loss({"distribution": d}, {"bins": t})
    assert float(loss) == pytest.approx(expected, rel=1e-6)


def test_detection_targets_come_from_bincodec():
    est = tiny(version="detection", num_bins=60)
    joints = np.array([[[0.1, -0.5, 0.99]]], np.float32)
    targets = est._targets(joints)
    expected = BinCodec(num_bins=60, radius=1.0).encode(joints.reshape(1, 3))
    np.testing.assert_array_equal(targets["bins"], expected)
    assert targets["bins"].shape == (1, 3, 60) and targets["bins"].sum() == 8  # 3 + 3 + 2 (edge)


# --- invariance, any N, gradients -----------------------------------------------------------------
@pytest.mark.parametrize("version", ["regression", "detection"])
def test_output_is_invariant_to_point_order(version):
    net = build(version, width=12, num_bins=20).eval()
    x = torch.randn(2, 64, 3)
    perm = torch.randperm(64)
    with torch.no_grad():
        a, b = net(x)["joints"], net(x[:, perm])["joints"]
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("version", ["regression", "detection"])
@pytest.mark.parametrize("n", [1, 7, 256, 1000])
def test_any_number_of_points(version, n):
    net = build(version, width=8, num_bins=12).eval()
    with torch.no_grad():
        out = net(torch.randn(2, n, 3))
    assert out["joints"].shape == (2, 21, 3) and torch.isfinite(out["joints"]).all()
    assert out["importance"].shape == (2, n, 63)


@pytest.mark.parametrize("version", ["regression", "detection"])
def test_gradients_reach_every_parameter(version):
    est = tiny(version=version, width=8, num_bins=12)
    net = est._build_network(21).train()
    joints = np.random.default_rng(0).uniform(-0.8, 0.8, (3, 21, 3)).astype(np.float32)
    targets = {k: torch.from_numpy(v) for k, v in est._targets(joints).items()}
    est._loss(net(torch.randn(3, 20, 3)), targets).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


# --- the estimator --------------------------------------------------------------------------------
@pytest.mark.parametrize("version", ["regression", "detection"])
def test_check_estimator(version):
    check_estimator(tiny(version=version, width=8, num_bins=12))


def test_invalid_parameters_fail_at_fit_not_init():
    data = make_fake_pointset(frames=4, points=32, joints=21)
    for bad in (
        {"version": "heatmap"},
        {"width": 0},
        {"num_bins": 1},
        {"radius": -1.0},
        {"head_hidden": -2},
    ):
        est = tiny(**bad)  # no logic in __init__
        with pytest.raises(HandbenchError):
            est.fit(data)


def test_overfits_a_handful_of_frames():
    # 4 frames, one step per epoch (300 steps): the loss must drop by orders of magnitude, and
    # the eval-mode predictions (batch norm running statistics) must be close too.
    data = make_fake_pointset(frames=4, points=48, joints=21, seed=5)
    est = tiny(width=32, epochs=300, batch_size=4, train_points=(48,), lr_final_fraction=0.0)
    est.fit(data)
    losses = [r["loss"] for r in est.history_]
    assert losses[-1] < losses[0] / 1000, (losses[0], losses[-1])
    err_mm = np.linalg.norm(est.predict(data.points) - data.joints, axis=-1).mean() * 150
    assert err_mm < 5.0, err_mm


def test_segmentation_from_importance():
    data = make_fake_pointset(frames=4, points=32, joints=21, seed=1)
    est = tiny(width=8, epochs=1).fit(data)
    pts = data.points[:2]
    g = est.importance(pts)
    assert g.shape == (2, 32, 63) and ((g >= 0) & (g <= 1)).all()
    seg = est.segment(pts, threshold=0.0)
    from handbench.core.joints import BIGHAND21

    np.testing.assert_array_equal(seg, BIGHAND21.part_ids[g.argmax(-1) // 3])
    assert seg.dtype == np.int64 and seg.shape == (2, 32)
    assert (est.segment(pts, threshold=1.01) == -1).all()  # everything below: background
    mid = float(np.median(g.max(-1)))
    part = est.segment(pts, threshold=mid)
    assert ((part == -1) == (g.max(-1) < mid)).all()


def test_segment_and_predict_before_fit():
    with pytest.raises(NotFittedError):
        tiny().segment(np.zeros((1, 4, 3), np.float32))
    with pytest.raises(NotFittedError):
        tiny().predict(np.zeros((1, 4, 3), np.float32))
