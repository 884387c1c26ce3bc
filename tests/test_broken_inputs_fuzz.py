"""Seeded fuzz tests over label and result lines (issue 15), config files and KINS json (issue 24).

Each case rewrites one label or result file of a small clean evaluation set with random mutations:
ones that keep every value (byte-order mark, CRLF, runs of spaces and tabs, blank lines, a missing final
newline, numbers re-spelt: 46.70 -> 46.7 / 4.670e1 / +46.70 / 046.70) and at most one that breaks a line
(a field dropped or added, a number replaced by garbage / nan / inf, a byte that is not UTF-8, a NUL, a
misspelt type). Property: a broken file raises KittiFormatError naming that file and exactly the broken
line; otherwise the AP figures equal those of the clean set exactly.
"""
import json
import re
from pathlib import Path

import numpy as np
import pytest

from neurocs.evaluation import evaluate_dirs
from neurocs.data.kitti import KittiFormatError, Labels, format_label_rows

N_CASES = 600
SEED = 15
REPO = Path(__file__).resolve().parents[1]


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


# ------------------------------------------------------------------------------------------ config loader (issue 24)

N_CONFIG_CASES = 400
_KEY_LINE = re.compile(r"^\s*[A-Za-z_]\w*:")


def _mutate_config(text: str, rng) -> tuple[str, int | None]:
    """(mutated text, 1-based line of a key given twice when that is the only mutation, else None)."""
    lines = text.splitlines()
    kind = int(rng.integers(9))
    if kind == 0:                                                    # a key line given twice
        keys = [i for i, l in enumerate(lines) if _KEY_LINE.match(l)]
        i = keys[int(rng.integers(len(keys)))]
        lines.insert(i + 1, lines[i])
        return "\n".join(lines) + "\n", i + 2
    for _ in range(int(rng.integers(1, 4))):
        i = int(rng.integers(len(lines)))
        k = int(rng.integers(8)) if kind == 8 else kind
        if k == 1:                                                   # a character dropped
            if lines[i]:
                j = int(rng.integers(len(lines[i])))
                lines[i] = lines[i][:j] + lines[i][j + 1:]
        elif k == 2:                                                 # a character inserted
            j = int(rng.integers(len(lines[i]) + 1))
            c = [":", "[", "{", "]", "\t", "'", '"', "- ", "&a", "*a", "!", "%", "\x00", "\udc80", "#", ","][int(rng.integers(16))]
            lines[i] = lines[i][:j] + c + lines[i][j:]
        elif k == 3:                                                 # a value replaced
            if ":" in lines[i]:
                key = lines[i].split(":", 1)[0]
                v = ["abc", "[", "1e", "-1", "null", "yes", "[1, 2", "{a: 1}", "1e400", "0x10", "~", "''", "3.5",
                     "[[]]", "!!binary aGk=", "99999999999999999999"][int(rng.integers(16))]
                lines[i] = f"{key}: {v}"
        elif k == 4:                                                 # indentation changed
            lines[i] = (" " * int(rng.integers(1, 5))) + lines[i] if rng.random() < 0.5 else lines[i].lstrip()
        elif k == 5:                                                 # two lines swapped
            j = int(rng.integers(len(lines)))
            lines[i], lines[j] = lines[j], lines[i]
        elif k == 6:                                                 # cut short
            lines = lines[:i + 1]
            lines[-1] = lines[-1][: int(rng.integers(len(lines[-1]) + 1))]
        else:                                                        # a line deleted
            del lines[i]
            if not lines:
                lines = [""]
    return "\n".join(lines) + ("\n" if rng.random() < 0.8 else ""), None


@pytest.mark.parametrize("source", ["pipeline.yaml", "configs/kitti.yaml"])
def test_fuzzed_config_files(tmp_path, source):
    """Property: a mutated config loads, or raises ConfigError naming the file (and, for a key given twice,
    the line); never another exception."""
    from neurocs.run.config import ConfigError, load_config
    text = (REPO / source).read_text()
    rng = np.random.default_rng(SEED + 24)
    path = tmp_path / "c.yaml"
    seen = {"loaded": 0, "errors": 0, "duplicates": 0}
    for case in range(N_CONFIG_CASES):
        mutated, dup_line = _mutate_config(text, rng)
        path.write_bytes(mutated.encode("utf-8", "surrogateescape"))
        try:
            load_config(path)
            assert dup_line is None, (case, mutated)
            seen["loaded"] += 1
        except ConfigError as e:
            assert str(e).startswith(f"{path}"), (case, mutated, str(e))
            assert "\n" not in str(e), (case, str(e))
            if dup_line is not None:
                assert str(e).startswith(f"{path}:{dup_line}: ") and "given twice" in str(e), (case, mutated, str(e))
                seen["duplicates"] += 1
            seen["errors"] += 1
    print(f"config fuzz ({source}): {seen}")
    assert seen["duplicates"] > 20 and seen["errors"] > N_CONFIG_CASES // 4 and seen["loaded"] > 20


# ------------------------------------------------------------------------------------------ KINS json reader (issue 24)

N_KINS_CASES = 400


def _clean_kins(path):
    from neurocs.data.kins import rle_encode, write_kins_json
    frames = []
    for f in range(3):
        masks = []
        for r in range(2):
            m = np.zeros((20, 30), bool)
            m[2 + r:10 + r, 3 + 5 * r:12 + 5 * r] = True
            masks.append((r, [3 + 5 * r, 2 + r, 12 + 5 * r, 10 + r], rle_encode(m), rle_encode(m), r, "Car"))
        frames.append({"image_id": 100 + f, "file_name": f"{f:06d}.png", "height": 20, "width": 30, "masks": masks})
    write_kins_json(path, frames)
    data = json.loads(Path(path).read_text())
    data["annotations"][0]["segmentation"] = [[3, 2, 12, 2, 12, 10, 3, 10]]      # a polygon too (2019 style)
    return data


_ODD = [None, "str", -1, 0, 1e300, float("nan"), [], {}, [1, 2], {"counts": "x"}, True, "000001.png", 10 ** 30,
        [[1, 2, 3]], {"counts": [1, 2], "size": [20, 30]}]


def _paths(obj, prefix=()):
    """Every (path of keys / indices) inside a parsed json."""
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:4]):
            out += _paths(v, prefix + (i,))
    return out


def _mutate_kins(data: dict, rng) -> bytes:
    import copy
    d = copy.deepcopy(data)
    kind = int(rng.integers(5))
    if kind == 3:                                                    # bytes cut short or garbled
        raw = json.dumps(d).encode()
        i = int(rng.integers(len(raw)))
        return raw[:i] if rng.random() < 0.5 else raw[:i] + bytes([int(rng.integers(256))]) + raw[i + 1:]
    for _ in range(int(rng.integers(1, 4))):
        ps = [p for p in _paths(d) if p]
        p = ps[int(rng.integers(len(ps)))]
        parent = d
        for k in p[:-1]:
            parent = parent[k]
        if kind == 0 and isinstance(parent, dict):                   # a key removed
            parent.pop(p[-1], None)
        elif kind == 1 or not isinstance(parent, (dict, list)):      # a value of another type
            parent[p[-1]] = _ODD[int(rng.integers(len(_ODD)))]
        elif kind == 2 and isinstance(parent, list):                 # an entry duplicated / removed
            if rng.random() < 0.5:
                parent.append(copy.deepcopy(parent[p[-1]]))
            else:
                del parent[p[-1]]
        else:                                                        # a number off by a lot
            v = parent[p[-1]]
            parent[p[-1]] = v * -7 + 3 if isinstance(v, (int, float)) and not isinstance(v, bool) else v
    return json.dumps(d, allow_nan=True).encode()


def test_fuzzed_kins_json(tmp_path):
    """Property: a mutated KINS json is read (and every frame's masks decode to the image size and match
    label rows), or a KinsFormatError names the file; never another exception."""
    from neurocs.data.kins import KinsFormatError, match_frame, parse_kins
    clean = _clean_kins(tmp_path / "clean.json")
    rng = np.random.default_rng(SEED + 2400)
    path = tmp_path / "k.json"
    seen = {"read": 0, "errors": 0}
    labels_box = np.array([[3, 2, 12, 10], [8, 3, 17, 11]], np.float64)
    for case in range(N_KINS_CASES):
        raw = _mutate_kins(clean, rng)
        path.write_bytes(raw)
        try:
            idx = parse_kins(path)
            for fid in idx.frames:
                m = match_frame(idx, fid, np.array(["Car", "Car"]), labels_box, image_shape=(20, 30))
                for a in m.ann:
                    if a is not None:
                        assert idx.decode(a.visible, (20, 30)).shape == (20, 30)
                        assert idx.decode(a.amodal, (20, 30)).shape == (20, 30)
            seen["read"] += 1
        except KinsFormatError as e:
            assert str(e).startswith(f"{path}: "), (case, raw[:300], str(e))
            seen["errors"] += 1
    print(f"KINS fuzz: {seen}")
    assert seen["errors"] > N_KINS_CASES // 5 and seen["read"] > N_KINS_CASES // 10
