"""Fingerprints of the input files a stage reads: the data part of its cache key on a KITTI root
(docs/DESIGN.md §4).

A fingerprint hashes, per input, each file's name, size and modification time (``st_mtime_ns``), never
its bytes: an edited label, a replaced KINS json or a new detections folder changes it, and it costs one
``stat`` per file (each frame folder is listed once per call: ``bench/bench_fingerprint.py``, figures in
docs/DESIGN.md §4). A stage declares what it reads (:class:`neurocs.run.stage.DataReads`: the splits, the parts of each
frame, other files); a stage that declares nothing is keyed by every file of every frame folder.

Inputs are named as ``status`` shows them when one changed: ``label_2 (train)`` is the label files of the
frames of ``ImageSets/train.txt``, ``split train`` that list itself, ``kins/instances.json`` the KINS
json, ``detections`` the base detector's folder, ``file <path>`` another file.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

from neurocs.run.stage import FRAME_PARTS, DataReads

__all__ = ["frame_folder", "data_fingerprints", "detections_fingerprint", "file_fingerprint", "FRAME_PARTS"]

_MISSING = "-"


def frame_folder(part: str, ds) -> tuple[str, str] | None:
    """(folder under training/, file extension) of a per-frame part, or None when the config names none
    (``depth_dir: ""``; ``masks`` with ``instance_format: kins``, a single json)."""
    if part == "image":
        return ds.image_dir, ".png"
    if part == "label":
        return "label_2", ".txt"
    if part == "calib":
        return "calib", ".txt"
    if part == "velodyne":
        return "velodyne", ".bin"
    if part == "depth":
        return (ds.depth_dir, ".png") if ds.depth_dir else None
    if part == "masks":
        return (ds.instance_dir, ".png") if ds.instance_format == "png" else None
    raise ValueError(f"unknown frame part {part!r} (known: {', '.join(FRAME_PARTS)})")


def _stat_line(name: str, path: str) -> str:
    try:
        st = os.stat(path)
    except OSError:
        return f"{name} {_MISSING}\n"
    return f"{name} {st.st_size} {st.st_mtime_ns}\n"


def _resolved(p: Path) -> str:
    """The resolved path as text (the path as given where it cannot be resolved)."""
    try:
        return str(p.resolve())
    except OSError:
        return str(p)


def file_fingerprint(path) -> str:
    """Hash of one file's resolved path, size and modification time ('-' parts when it is missing)."""
    where = _resolved(Path(path).expanduser())
    return hashlib.sha256(_stat_line(where, where).encode()).hexdigest()[:16]


def _folder_stats(folder: Path) -> dict[str, tuple[int, int]]:
    """{file name: (size, mtime_ns)} of the files directly in ``folder`` (one scandir pass; {} if missing)."""
    out: dict[str, tuple[int, int]] = {}
    try:
        with os.scandir(folder) as it:
            for e in it:
                try:
                    st = e.stat()
                except OSError:
                    continue
                out[e.name] = (st.st_size, st.st_mtime_ns)
    except OSError:
        pass
    return out


def _frames_fingerprint(stats: dict[str, tuple[int, int]], ids: list[str], ext: str) -> str:
    get = stats.get
    lines = []
    for fid in ids:
        name = fid + ext
        st = get(name)
        lines.append(f"{name} {st[0]} {st[1]}\n" if st else f"{name} {_MISSING}\n")
    return hashlib.sha256("".join(lines).encode()).hexdigest()[:16]


def _stats_fingerprint(stats: dict[str, tuple[int, int]]) -> str:
    text = "".join(f"{name} {st[0]} {st[1]}\n" for name, st in sorted(stats.items()))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _tree_fingerprint(folder: Path) -> str:
    """Every file under ``folder`` (relative path, size, mtime), in sorted order; '-' when it is missing."""
    h = hashlib.sha256()
    if not folder.is_dir():
        return _MISSING
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames.sort()
        rel = os.path.relpath(dirpath, folder)
        for name in sorted(filenames):
            h.update(_stat_line(os.path.join(rel, name), os.path.join(dirpath, name)).encode())
    return h.hexdigest()[:16]


def _split_ids(root: Path, split: str, max_frames: int) -> tuple[str, list[str]]:
    """(hash of ImageSets/<split>.txt, its frame ids, at most max_frames of them); a missing or unreadable
    list has no frames (check_inputs reports it before anything runs)."""
    f = root / "ImageSets" / f"{split}.txt"
    try:
        raw = f.read_bytes()
    except OSError:
        return _MISSING, []
    ids = [x.strip() for x in raw.decode("utf-8-sig", "replace").split() if x.strip()]
    if max_frames > 0:
        ids = ids[:max_frames]
    return hashlib.sha256(raw).hexdigest()[:16], ids


def data_fingerprints(root, ds, reads: DataReads | None, memo: dict | None = None,
                      frames: bool = True) -> dict[str, str]:
    """{input name: fingerprint} of what a stage reads of the KITTI root ``root`` (``ds``: the dataset
    config section). ``reads`` None = every file of every frame folder and every split list. ``frames``
    False = only ``reads.files`` (the synthetic world: its frames are named by the world's identity).
    ``memo`` shares the work between the stages of one call."""
    memo = {} if memo is None else memo
    root = Path(root)
    tr = root / "training"
    out: dict[str, str] = {}
    for f in (reads.files if reads is not None else ()):
        if f:
            key = ("file", str(f))
            if key not in memo:
                memo[key] = file_fingerprint(f)
            out[f"file {f}"] = memo[key]
    if not frames:
        return out
    parts = FRAME_PARTS if reads is None else reads.frames
    if "masks" in parts and ds.instance_format == "kins":
        key = ("file", str(tr / ds.kins_json))
        if key not in memo:
            memo[key] = file_fingerprint(tr / ds.kins_json)
        out[ds.kins_json] = memo[key]
    if reads is None:
        sets = root / "ImageSets"
        key = ("tree", str(sets))
        if key not in memo:
            memo[key] = _tree_fingerprint(sets)
        out["ImageSets"] = memo[key]
        for part in parts:
            fe = frame_folder(part, ds)
            if fe is None:
                continue
            out[f"{fe[0]} (all files)"] = _stats_fingerprint(_stats(memo, tr / fe[0]))
        return out
    for split in dict.fromkeys(reads.splits):
        key = ("split", str(root), split, ds.max_frames)
        if key not in memo:
            memo[key] = _split_ids(root, split, ds.max_frames)
        digest, ids = memo[key]
        out[f"split {split}"] = digest
        for part in parts:
            fe = frame_folder(part, ds)
            if fe is None:
                continue
            fkey = ("frames", str(tr / fe[0]), fe[1], split, digest, ds.max_frames)
            if fkey not in memo:
                memo[fkey] = _frames_fingerprint(_stats(memo, tr / fe[0]), ids, fe[1])
            out[f"{fe[0]} ({split})"] = memo[fkey]
    return out


def _stats(memo: dict, folder: Path) -> dict[str, tuple[int, int]]:
    """The folder's file stats, read once per ``memo`` (one call of stage_data_inputs)."""
    key = ("stats", str(folder))
    if key not in memo:
        memo[key] = _folder_stats(folder)
    return memo[key]


def detections_fingerprint(folder) -> str:
    """Hash of a detections folder: its resolved path and every file under it (name, size, mtime)."""
    p = Path(folder).expanduser()
    return hashlib.sha256(f"{_resolved(p)}|{_tree_fingerprint(p)}".encode()).hexdigest()[:16]
