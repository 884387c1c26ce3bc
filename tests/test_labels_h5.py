import h5py
import numpy as np
import pytest

from neurocs.data import labels_h5 as L


def _write(path, n=3, S=8, complete=True):
    f = L.create_label_file(path, n, S, "train", "k1", "stage2: {}\n")
    for i in range(n):
        f["frame_id"][i] = f"{i:06d}".encode()
        f["row"][i] = i
        f["nocs"][i] = np.full((S, S, 3), 0.25 * (i % 2), np.float16)
        f["mask"][i] = 1
        if complete or i < n - 1:
            f["done"][i] = True
    if complete:
        L.mark_complete(f)
    f.close()


def test_round_trip(tmp_path):
    _write(tmp_path / "a.h5")
    with L.open_label_file(tmp_path / "a.h5") as f:
        inst = L.read_instance(f, 1)
        assert inst.frame_id == "000001" and inst.row == 1 and inst.nocs.shape == (8, 8, 3) and inst.nocs[0, 0, 0] == 0.25
        assert L.read_index(f)["frame_id"].tolist() == ["000000", "000001", "000002"]


def test_incomplete_refused(tmp_path):
    _write(tmp_path / "a.h5", complete=False)
    with pytest.raises(L.LabelFileError, match=r"a.h5: incomplete label file"):
        L.open_label_file(tmp_path / "a.h5")
    with h5py.File(tmp_path / "a.h5", "a") as f, pytest.raises(L.LabelFileError, match="1 of 3 instances not rendered"):
        L.mark_complete(f)


def test_other_schema_and_truncated_refused(tmp_path):
    _write(tmp_path / "a.h5")
    with h5py.File(tmp_path / "a.h5", "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(L.LabelFileError, match=r"a.h5: schema version 99"):
        L.open_label_file(tmp_path / "a.h5")
    _write(tmp_path / "b.h5")
    data = (tmp_path / "b.h5").read_bytes()
    (tmp_path / "c.h5").write_bytes(data[: len(data) // 3])
    with pytest.raises(L.LabelFileError, match=r"c.h5: not a readable HDF5 file"):
        L.open_label_file(tmp_path / "c.h5")
