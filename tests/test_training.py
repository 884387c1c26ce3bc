"""neurocs.train.training (the loop scaffold of stages 1 and 3) and neurocs.utils.atomic."""
from __future__ import annotations

import json

import pytest
import torch

from neurocs.utils.atomic import atomic_path, atomic_write_text
from neurocs.train.training import TrainingRun


def test_log_feeds_writers_and_resume_cuts_the_log_to_the_checkpoint(tmp_path):
    seen = []
    tr = TrainingRun(tmp_path, step_key="epoch", writers=[lambda s, d: seen.append((s, d))])
    assert tr.resume(lambda ck: 0) is None                      # nothing to resume
    for e in (1, 2, 3):
        tr.log(e, {"loss": 1.0 / e})
        if e == 2:
            tr.save({"epoch": 2, "w": torch.tensor([2.0])})
    assert seen == [(1, {"loss": 1.0}), (2, {"loss": 0.5}), (3, {"loss": 1.0 / 3})]
    assert [json.loads(s) for s in tr.metrics_path.read_text().splitlines()][0] == {"epoch": 1, "loss": 1.0}
    # a run killed after logging epoch 3 but before its checkpoint resumes at 2; the log holds 1, 2 only
    got = {}
    tr2 = TrainingRun(tmp_path, step_key="epoch")
    assert tr2.resume(lambda ck: got.update(ck) or ck["epoch"]) == 2
    assert torch.equal(got["w"], torch.tensor([2.0]))
    assert [r["epoch"] for r in tr2.records()] == [1, 2]
    tr2.finish()
    assert not tr2.checkpoint_path.exists()
    # a fresh start (no checkpoint) drops an old log
    assert TrainingRun(tmp_path).resume(lambda ck: 0) is None and not tr2.metrics_path.exists()


def test_progress_hook_and_world_of_one_wrap(tmp_path):
    calls = []
    tr = TrainingRun(tmp_path, on_progress=calls.append)
    tr.progress(1)
    tr.progress(2)
    assert calls == [1, 2]
    m = torch.nn.Linear(2, 2)
    assert tr.wrap(m, "cpu") is m


def test_unreadable_checkpoint_names_the_file(tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RuntimeError, match="checkpoint.pt: unreadable resumable checkpoint"):
        TrainingRun(tmp_path).resume(lambda ck: 0)


def test_atomic_write_leaves_old_file_or_new_and_no_temporary(tmp_path):
    p = tmp_path / "a" / "f.txt"
    atomic_write_text(p, "one")
    with pytest.raises(ZeroDivisionError):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            1 / 0
    assert p.read_text() == "one" and sorted(x.name for x in p.parent.iterdir()) == ["f.txt"]


def test_seeds_are_seed_sequence_streams():
    import numpy as np

    from neurocs.utils import seeds
    a = seeds.rng(3, 1, 11).standard_normal(4)
    assert np.array_equal(a, np.random.default_rng([3, 1, 11]).standard_normal(4))   # same stream
    assert not np.array_equal(a, seeds.rng(3, 1, 12).standard_normal(4))
    # names are stable words: the same name gives the same seed, another name another one
    assert seeds.torch_seed(0, "val/pnp") == seeds.torch_seed(0, "val/pnp") != seeds.torch_seed(0, "val/oracle")
    assert 0 <= seeds.torch_seed(5, 2) < 2 ** 63
    g1, g2 = seeds.torch_generator(1, "x"), seeds.torch_generator(1, "x")
    assert torch.equal(torch.rand(3, generator=g1), torch.rand(3, generator=g2))
    with pytest.raises(ValueError, match=">= 0"):
        seeds.rng(0, -1)
