"""A resumed stage's event file sorts after the killed run's (readers replay a folder's files in name
order, and a same-second name sorts by a counter that can gain a digit: '...9' > '...10')."""
from __future__ import annotations

import time

import pytest


def test_a_new_event_file_sorts_after_every_existing_one(tmp_path):
    pytest.importorskip("torch.utils.tensorboard")
    from neurocs.train.tb import open_board
    now = int(time.time())
    fake = tmp_path / f"events.out.tfevents.{now + 1}.host.1.9"          # an earlier file of the coming second
    fake.write_bytes(b"")
    b = open_board(tmp_path)
    b(10, {"loss": 1.0})
    b.close()
    names = sorted(p.name for p in tmp_path.glob("events.out.tfevents.*"))
    assert names[0] == fake.name and len(names) == 2
    assert int(names[1].split(".")[3]) > now + 1                          # strictly later second: sorts after
