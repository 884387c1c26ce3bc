"""The binned NOCS head (stage3.nocs_bins) and the metric NOCS weighting (stage3.nocs_weighting): hand-computed
encodings, the fast loss against its slow full-resolution reference, decoding to a mode, flip equivariance,
the artifact round trip and a few steps that learn."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from neurocs.run.config import ConfigError, load_config
from stage3_student.losses import (nocs_bins_loss, nocs_channel_weights, nocs_loss, pooled_two_hot, two_hot)
from stage3_student.model import (Student, bin_centres, decode_nocs_bins, flip_prediction,
                                  load_student)

torch.set_num_threads(2)


def test_bin_centres_and_two_hot_hand_values():
    c = bin_centres(4)
    assert c.tolist() == [-0.375, -0.125, 0.125, 0.375]
    t = two_hot(torch.tensor([0.0, -0.125, -0.25, 0.3, -0.5, 0.5]), 4)
    torch.testing.assert_close(t, torch.tensor([[0, 0.5, 0.5, 0], [0, 1, 0, 0], [0.5, 0.5, 0, 0], [0, 0, 0.3, 0.7],
                                                [1, 0, 0, 0], [0, 0, 0, 1]]))
    y = torch.rand(500, generator=torch.Generator().manual_seed(0)) - 0.5
    t = two_hot(y, 32)
    c = bin_centres(32)
    torch.testing.assert_close(t.sum(-1), torch.ones(500))
    torch.testing.assert_close((t * c).sum(-1), y.clamp(float(c[0]), float(c[-1])))   # its mean is the value


def test_decode_recovers_two_hot_values_and_follows_a_mode():
    y = torch.rand(2, 5, 5, 3, generator=torch.Generator().manual_seed(1)) - 0.5
    c = bin_centres(32)
    torch.testing.assert_close(decode_nocs_bins(two_hot(y, 32)), y.clamp(float(c[0]), float(c[-1])))
    # a car whose crop does not tell front from back: 0.45 at o_x = -0.4, 0.55 at o_x = +0.4 (bins 3 and 28)
    p = torch.zeros(1, 1, 1, 3, 32)
    p[..., 3] = 0.45
    p[..., 28] = 0.55
    o = decode_nocs_bins(p)
    assert o[0, 0, 0, 0].item() == pytest.approx(float(c[28]))         # the more likely mode, not 0.5 * (-0.4 + 0.4)
    # the window is shifted inside the range at its ends: all mass on bin 0 and 2 bins of 1 % beside it
    p = torch.zeros(1, 1, 1, 3, 8)
    p[..., 0], p[..., 1], p[..., 2], p[..., 7] = 0.9, 0.05, 0.05, 0.0
    o = decode_nocs_bins(p, window=1)
    c8 = bin_centres(8)
    assert o[0, 0, 0, 0].item() == pytest.approx(float(0.9 * c8[0] + 0.05 * c8[1] + 0.05 * c8[2]))
    with pytest.raises(ValueError, match=r"\[B, h, w, 3, K\]"):
        decode_nocs_bins(torch.zeros(1, 3, 8, 2, 2))


def test_decode_resizes_to_the_crop_like_the_mask():
    y = torch.rand(1, 4, 4, 3, generator=torch.Generator().manual_seed(2)) - 0.5
    o = decode_nocs_bins(two_hot(y * 0.9, 16), size=8)
    want = F.interpolate(decode_nocs_bins(two_hot(y * 0.9, 16)).permute(0, 3, 1, 2), size=(8, 8), mode="bilinear",
                         align_corners=False).permute(0, 2, 3, 1)
    torch.testing.assert_close(o, want)


def _slow_bins_loss(logits, target, valid, weights=None):
    """The obvious reference: nearest-upsample the logits to the crop and average the two-hot cross-entropy
    over the valid pixels (axes summed)."""
    B, h, w, A, K = logits.shape
    S = target.shape[1]
    up = logits.permute(0, 3, 4, 1, 2).reshape(B, A * K, h, w)
    up = F.interpolate(up, size=(S, S), mode="nearest").view(B, A, K, S, S).permute(0, 3, 4, 1, 2)
    total, n = 0.0, 0
    for b in range(B):
        for i in range(S):
            for j in range(S):
                if not valid[b, i, j]:
                    continue
                n += 1
                for a in range(A):
                    ce = -(two_hot(target[b, i, j, a], K) * torch.log_softmax(up[b, i, j, a], -1)).sum()
                    total += ce * (1.0 if weights is None else weights[b, a])
    return total / max(n, 1)


def test_pooled_loss_equals_the_full_resolution_reference():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 3, 3, 3, 8, generator=g)
    target = torch.rand(2, 6, 6, 3, generator=g) - 0.5
    valid = torch.rand(2, 6, 6, generator=g) > 0.4
    target[~valid] = float("nan")                       # outside the mask the labels may be anything
    weights = torch.rand(2, 3, generator=g) + 0.5
    for w in (None, weights):
        fast = nocs_bins_loss(logits, target, valid, w)
        torch.testing.assert_close(fast, _slow_bins_loss(logits, target, valid, w).to(fast))
    ref = (two_hot(torch.nan_to_num(target), 8) * valid[..., None, None]).view(2, 3, 2, 3, 2, 3, 8).sum((2, 4))
    torch.testing.assert_close(pooled_two_hot(target, valid, 2, 8), ref)
    assert nocs_bins_loss(logits, target, torch.zeros_like(valid)).item() == 0.0
    with pytest.raises(ValueError, match="tile"):
        nocs_bins_loss(logits, target[:, :5, :5], valid[:, :5, :5])


def test_bins_loss_is_least_at_the_two_hot_distribution():
    y = torch.full((1, 2, 2, 3), 0.1)
    valid = torch.ones(1, 2, 2, dtype=torch.bool)
    best = torch.log(two_hot(torch.full((1, 1, 1, 3), 0.1), 8).clamp(min=1e-9))
    at = nocs_bins_loss(best, y, valid)
    h = -(two_hot(torch.tensor(0.1), 8) * torch.log(two_hot(torch.tensor(0.1), 8).clamp(min=1e-9))).sum() * 3
    assert at.item() == pytest.approx(h.item(), abs=1e-5)     # the two-hot's entropy, summed over the axes
    g = torch.Generator().manual_seed(4)
    for _ in range(5):
        assert nocs_bins_loss(best + 0.3 * torch.randn(best.shape, generator=g), y, valid) > at


def test_metric_channel_weights_hand_values():
    w = nocs_channel_weights(torch.tensor([[4.0, 1.5, 1.5], [3.0, 3.0, 3.0]]), "metric")
    torch.testing.assert_close(w, torch.tensor([[1.7142857, 0.6428571, 0.6428571], [1.0, 1.0, 1.0]]))
    assert nocs_channel_weights(torch.ones(2, 3), "nocs") is None
    with pytest.raises(ValueError, match="weighting"):
        nocs_channel_weights(torch.ones(2, 3), "cm")
    # one valid pixel with error (0.1, 0.2, 0) in NOCS units, weights (2, 0.5, 1): l1 = 0.2 + 0.1
    nocs = torch.tensor([[[[0.1, 0.2, 0.0]]]])
    got = nocs_loss(nocs, torch.zeros_like(nocs), torch.ones(1, 1, 1, dtype=torch.bool), "l1",
                    torch.tensor([[2.0, 0.5, 1.0]]))
    assert got.item() == pytest.approx(0.3)


def _bins_student(**kw):
    torch.manual_seed(0)
    return Student(crop_size=32, bf16=False, backbone_width=16, backbone_stages=3, decoder_channels=16,
                   score_channels=16, nocs_bins=8, **kw)


def test_binned_student_shapes_flip_and_tta():
    m = _bins_student().eval()
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(5))
    p = m(x)
    assert p.nocs_logits.shape == (2, 16, 16, 3, 8) and p.nocs.shape == (2, 32, 32, 3)
    torch.testing.assert_close(p.nocs, decode_nocs_bins(torch.softmax(p.nocs_logits, -1), size=32))
    q = flip_prediction(p)
    # the flipped logits decode to the flipped NOCS (o_z negated): the o_z bins are reversed
    want = p.nocs.flip(2) * torch.tensor([1.0, 1.0, -1.0])
    torch.testing.assert_close(decode_nocs_bins(torch.softmax(q.nocs_logits, -1), size=32), want, atol=1e-6, rtol=0)
    torch.testing.assert_close(flip_prediction(q).nocs_logits, p.nocs_logits)
    # TTA decodes the mean of the two passes' probabilities
    t = m.predict(x, tta_flip=True)
    pf = flip_prediction(m(x.flip(3)))
    avg = 0.5 * (torch.softmax(p.nocs_logits, -1) + torch.softmax(pf.nocs_logits, -1))
    torch.testing.assert_close(t.nocs, decode_nocs_bins(avg, size=32))
    assert m.predict(x, tta_flip=False).nocs_logits is None


def test_binned_student_artifact_round_trip(tmp_path):
    m = _bins_student().eval()
    torch.save(m.checkpoint({"k": 1}), tmp_path / "model.pt")
    assert m.checkpoint()["kwargs"]["nocs_bins"] == 8
    assert "nocs_bins" not in Student(crop_size=32, bf16=False).kwargs      # older artifacts load unchanged
    st = load_student(tmp_path / "model.pt")
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(st.predict(x).nocs, m.predict(x).nocs)
    with pytest.raises(ValueError, match="nocs_bins"):
        Student(crop_size=32, nocs_bins=1)


def test_config_range_of_nocs_bins():
    assert load_config(None, ["stage3.nocs_bins=32"]).stage3.nocs_bins == 32
    for bad in ("1", "-2", "1000"):
        with pytest.raises(ConfigError, match="nocs_bins"):
            load_config(None, [f"stage3.nocs_bins={bad}"])
    with pytest.raises(ConfigError):
        load_config(None, ["stage3.nocs_weighting=cm"])


def test_a_few_steps_of_the_binned_head_learn_a_fixed_map():
    """The head alone can fit one crop's NOCS: the decoded error falls well below the zero map's."""
    m = _bins_student().train()
    x = torch.rand(4, 3, 32, 32, generator=torch.Generator().manual_seed(7))
    u = torch.linspace(-0.4, 0.4, 32)
    target = torch.stack([u[None, :].expand(32, 32), u[:, None].expand(32, 32), 0.5 * u[None, :].expand(32, 32)], -1)
    target = target[None].expand(4, -1, -1, -1).contiguous()
    valid = torch.ones(4, 32, 32, dtype=torch.bool)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    for _ in range(60):
        loss = nocs_bins_loss(m(x).nocs_logits, target, valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    err = (m.predict(x, tta_flip=False).nocs - target).abs().mean().item()
    assert err < 0.3 * target.abs().mean().item(), err
    assert math.isfinite(loss.item())
