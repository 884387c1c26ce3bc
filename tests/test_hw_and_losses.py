"""neurocs.utils.hw (native bf16 detection) and the stage-3 NOCS loss kinds: hand-computed cases."""
from __future__ import annotations

import pytest
import torch

from neurocs.utils import hw
from stage3_student.losses import SMOOTH_L1_BETA, nocs_loss

AMX = "processor\t: 0\nflags\t\t: fpu sse avx512f amx_bf16 amx_tile\n"
PLAIN = "processor\t: 0\nflags\t\t: fpu sse avx512f avx512bw\n"
ZEN4 = "processor\t: 0\nflags\t\t: fpu avx512f avx512_bf16\n"


def test_native_bf16_from_cpu_flags():
    assert hw.cpu_flags(AMX) == {"fpu", "sse", "avx512f", "amx_bf16", "amx_tile"}
    assert hw.native_bf16("cpu", AMX) and hw.native_bf16("cpu", ZEN4)
    assert not hw.native_bf16("cpu", PLAIN) and not hw.native_bf16("cpu", "")
    assert hw.resolve_bf16("auto", "cpu", AMX) is True and hw.resolve_bf16("auto", "cpu", PLAIN) is False
    assert hw.resolve_bf16(True, "cpu", PLAIN) is True and hw.resolve_bf16(False, "cpu", AMX) is False
    with pytest.raises(ValueError, match="bf16"):
        hw.resolve_bf16("yes", "cpu", AMX)


def test_bf16_auto_is_a_valid_config_value():
    from neurocs.run.config import ConfigError, load_config
    assert load_config(None, ["stage3.bf16=auto"]).stage3.bf16 == "auto"
    assert load_config(None, ["stage3.bf16=true"]).stage3.bf16 is True
    with pytest.raises(ConfigError):
        load_config(None, ["stage3.bf16=maybe"])


def test_nocs_loss_kinds_hand_values():
    # two valid pixels with errors (0.1, 0, 0) and (0.02, -0.2, 0); one invalid pixel with a huge error
    nocs = torch.tensor([[[[0.1, 0.0, 0.0], [0.02, -0.2, 0.0], [5.0, 5.0, 5.0]]]])
    target = torch.zeros_like(nocs)
    valid = torch.tensor([[[True, True, False]]])
    assert nocs_loss(nocs, target, valid, "l2").item() == pytest.approx((0.01 + 0.0004 + 0.04) / 2)
    assert nocs_loss(nocs, target, valid, "l1").item() == pytest.approx((0.1 + 0.02 + 0.2) / 2)
    b = SMOOTH_L1_BETA   # 0.05: 0.1 and 0.2 are linear, 0.02 quadratic
    want = ((0.1 - b / 2) + (0.5 * 0.02 ** 2 / b + 0.2 - b / 2)) / 2
    assert nocs_loss(nocs, target, valid, "smooth_l1").item() == pytest.approx(want)
    with pytest.raises(ValueError, match="unknown kind"):
        nocs_loss(nocs, target, valid, "l3")


def test_label_set_frame_fraction_keeps_whole_frames():
    import numpy as np
    from stage3_student.data import LabelSet
    n = 10
    fids = np.array(["a", "a", "b", "c", "c", "c", "d", "e", "e", "f"])
    ls = LabelSet(path=None, frame_id=fids, row=np.arange(n), window=np.zeros((n, 4), np.int64),
                  box=np.zeros((n, 7)), bbox=np.zeros((n, 4)), P2=np.zeros((n, 3, 4)),
                  nocs=np.arange(n, dtype=np.float16)[:, None, None, None] * np.ones((1, 2, 2, 3), np.float16),
                  mask=np.zeros((n, 2, 2), np.uint8), labelled=np.ones((n, 2, 2), bool))
    assert ls.frame_fraction(1.0, 0) is ls
    half = ls.frame_fraction(0.5, 3)
    kept = set(half.frame_id.tolist())
    assert len(kept) == 3                                        # round(0.5 * 6 frames)
    assert all((fids == f).sum() == (half.frame_id == f).sum() for f in kept)   # whole frames
    assert (np.diff(half.row) > 0).all()                           # file order kept
    np.testing.assert_array_equal(half.nocs[:, 0, 0, 0], half.row.astype(np.float16))   # maps follow their rows
    assert set(ls.frame_fraction(0.5, 3).frame_id) == kept       # seeded
    with pytest.raises(ValueError, match="train_fraction"):
        ls.frame_fraction(0.0, 0)


def test_mask_loss_kinds_hand_values():
    import math
    from stage3_student.losses import mask_loss
    logit = torch.tensor([[[0.0, 2.0]]])
    p, m = torch.sigmoid(logit), torch.tensor([[[1.0, 0.0]]])
    sig2 = 1 / (1 + math.exp(-2.0))
    assert float(mask_loss(p, m)) == pytest.approx(((0.5 - 1) ** 2 + sig2 ** 2) / 2)
    assert float(mask_loss(p, m, "bce", logit)) == pytest.approx((math.log(2) + math.log(1 + math.exp(2.0))) / 2, rel=1e-6)
    with pytest.raises(ValueError, match="logit"):
        mask_loss(p, m, "bce")
    with pytest.raises(ValueError, match="unknown"):
        mask_loss(p, m, "dice", logit)
