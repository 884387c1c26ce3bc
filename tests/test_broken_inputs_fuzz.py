"""Seeded fuzz test over label and result lines (issue 15).

Each case rewrites one label or result file of a small clean evaluation set with random mutations:
ones that keep every value (byte-order mark, CRLF, runs of spaces and tabs, blank lines, a missing final
newline, numbers re-spelt: 46.70 -> 46.7 / 4.670e1 / +46.70 / 046.70) and at most one that breaks a line
(a field dropped or added, a number replaced by garbage / nan / inf, a byte that is not UTF-8, a NUL, a
misspelt type). Property: a broken file raises KittiFormatError naming that file and exactly the broken
line; otherwise the AP figures equal those of the clean set exactly.
"""
from pathlib import Path

import numpy as np
import pytest

from neurocs.evaluation import evaluate_dirs
from neurocs.kitti import KittiFormatError, Labels, format_label_rows

N_CASES = 600
SEED = 15


def _clean_set(rng) -> tuple[dict, dict]:
    """{fid: label text}, {fid: result text}: 6 frames of cars (and a DontCare) with noisy detections."""
    labels, results = {}, {}
    for f in range(6):
        n = int(rng.integers(2, 5))
        z = rng.uniform(8, 50, n)
        x = rng.uniform(-8, 8, n)
        u = 621 + 721 * x / z
        h2d = 721 * 1.5 / z
        bbox = np.stack([u - h2d, 180 - h2d / 2, u + h2d, 180 + h2d / 2], 1)
        ry = rng.uniform(-3, 3, n)
        common = dict(truncated=np.zeros(n), occluded=rng.integers(0, 2, n), alpha=ry - np.arctan2(x, z))
        gt = Labels.from_arrays(["Car"] * n, bbox=bbox, dims=np.tile([1.5, 1.6, 3.9], (n, 1)),
                                loc=np.stack([x, np.full(n, 1.65), z], 1), ry=ry, **common)
        labels[f"{f:06d}"] = format_label_rows(gt, False) + (
            "DontCare -1 -1 -10.00 503.89 169.71 590.61 190.13 -1 -1 -1 -1000.00 -1000.00 -1000.00 -10.00\n")
        noise = rng.normal(0, 1, (n, 3)) * [0.3, 0.05, 0.6]
        dt = Labels.from_arrays(["Car"] * n, bbox=bbox + rng.normal(0, 2, (n, 4)), dims=gt.dims * rng.uniform(0.95, 1.05, (n, 3)),
                                loc=gt.loc + noise, ry=ry + rng.normal(0, 0.1, n), score=rng.uniform(0.1, 1, n), **common)
        results[f"{f:06d}"] = format_label_rows(dt, True)
    return labels, results


def _respell(tok: str, rng) -> str:
    """The same number written differently (float() of each gives the same double)."""
    try:
        v = float(tok)
    except ValueError:
        return tok
    forms = [tok, f"{v!r}", f"{v:.12e}"]
    if not tok.startswith("-"):
        forms.append("+" + tok)
    if "." in tok:
        forms.append(tok + "0")
        if not tok.startswith("-"):
            forms.append("0" + tok)
    out = forms[int(rng.integers(len(forms)))]
    assert float(out) == v
    return out


def _break(line: str, rng, n_fields: int) -> str:
    parts = line.split(" ")
    kind = int(rng.integers(7))
    if kind == 0:                                            # a field dropped
        del parts[int(rng.integers(len(parts)))]
    elif kind == 1:                                          # a field added
        parts.insert(int(rng.integers(1, len(parts) + 1)), "0.5")
    elif kind == 2:                                          # a number replaced by garbage
        parts[int(rng.integers(1, n_fields))] = ["abc", "nan", "inf", "-inf", "1.2.3", "1,5", "0x10"][int(rng.integers(7))]
    elif kind == 3:                                          # a misspelt type
        parts[0] = ["Cra", "car_", "Vehicle", "Car1"][int(rng.integers(4))]
    elif kind == 4:                                          # a NUL inside a field
        i = int(rng.integers(len(parts)))
        parts[i] = parts[i][:1] + "\x00" + parts[i][1:]
    elif kind == 5:                                          # fields glued together
        i = int(rng.integers(1, len(parts)))
        parts[i - 1:i + 1] = [parts[i - 1] + parts[i]]
    else:                                                    # a byte that is not UTF-8 (0xe9: latin-1 e-acute)
        i = int(rng.integers(len(line) + 1))
        return line[:i] + "\udce9" + line[i:]
    return " ".join(parts)


def _mutate(text: str, rng, n_fields: int) -> tuple[bytes, int | None]:
    """(bytes of the mutated file, 1-based line number of the broken line or None)."""
    rows = text.splitlines()
    out: list[str] = []
    spaces = rng.random() < 0.5
    for row in rows:
        toks = [_respell(t, rng) if rng.random() < 0.3 else t for t in row.split(" ")]
        if spaces:
            seps = [[" ", "  ", "\t", " \t "][int(rng.integers(4))] for _ in toks[1:]]
            row = toks[0] + "".join(s + t for s, t in zip(seps, toks[1:]))
        else:
            row = " ".join(toks)
        if rng.random() < 0.1:
            row = "  " + row + " \t"
        out.append(row)
        if rng.random() < 0.15:
            out.append(["", " ", "\t"][int(rng.integers(3))])
    broken = None
    if rng.random() < 0.5:
        data_rows = [i for i, r in enumerate(out) if r.strip()]
        broken = data_rows[int(rng.integers(len(data_rows)))]
        bad = _break(" ".join(out[broken].split()), rng, n_fields)
        out[broken] = bad
    eol = "\r\n" if rng.random() < 0.3 else "\n"
    body = eol.join(out) + (eol if rng.random() < 0.8 else "")
    raw = body.encode("utf-8", "surrogateescape")           # "\udce9" -> the byte 0xe9 (not UTF-8 here)
    if rng.random() < 0.3:
        raw = b"\xef\xbb\xbf" + raw
    return raw, None if broken is None else broken + 1


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    rng = np.random.default_rng(SEED)
    labels, results = _clean_set(rng)
    root = tmp_path_factory.mktemp("fuzz")
    (root / "label_2").mkdir()
    (root / "res").mkdir()
    for fid in labels:
        (root / "label_2" / f"{fid}.txt").write_text(labels[fid])
        (root / "res" / f"{fid}.txt").write_text(results[fid])
    want = evaluate_dirs(root / "label_2", root / "res")
    assert want.num_gt > 10 and 5 < want.ap40["iou_0.5"]["3d"]["moderate"] < 100   # a set where errors show
    return root, labels, results, want


def test_fuzzed_label_and_result_lines(clean):
    root, labels, results, want = clean
    rng = np.random.default_rng(SEED + 1)
    tried = {"errors": 0, "same_ap": 0}
    for case in range(N_CASES):
        is_result = bool(rng.integers(2))
        fid = sorted(labels)[int(rng.integers(len(labels)))]
        path = root / ("res" if is_result else "label_2") / f"{fid}.txt"
        clean_text = (results if is_result else labels)[fid]
        raw, broken = _mutate(clean_text, rng, 16 if is_result else 15)
        path.write_bytes(raw)
        try:
            if broken is not None:
                with pytest.raises(KittiFormatError) as e:
                    evaluate_dirs(root / "label_2", root / "res")
                assert str(e.value).startswith(f"{path}:{broken}: "), (case, raw, str(e.value))
                tried["errors"] += 1
            else:
                got = evaluate_dirs(root / "label_2", root / "res")
                assert got.ap40 == want.ap40 and got.ap11 == want.ap11, (case, raw)
                assert got.num_gt == want.num_gt and got.num_dt == want.num_dt
                tried["same_ap"] += 1
        finally:
            path.write_text(clean_text)
    print(f"fuzz: {N_CASES} cases, {tried['errors']} broken files named with their line, "
          f"{tried['same_ap']} reformatted files with the clean AP")
    assert tried["errors"] > N_CASES // 4 and tried["same_ap"] > N_CASES // 4
