"""Probe: user mistakes and faults run through the CLI, each in its own process with a timeout (issue 24).

    .venv/bin/python scripts/probe_faults.py [--only SUBSTRING] [--timeout 120] [--json out.json] [-v]

Each case sets up a small tree in a temporary folder (a KITTI-layout root with published stand-in
artifacts, label / result files, configs, a synthetic world), makes one mistake or injects one fault
(a full disk, a read-only folder, a half-written checkpoint: monkeypatched in the child process, since
chmod does not stop root), runs ``neurocs-pipeline ...`` and classifies what happened:

  clear      the expected one line ``Error: <file>...: <what>`` (exit 1) naming what it must name
  correct    a command that should succeed did, with the right result (e.g. status says ``stale`` and
             names the edited input, a damaged artifact shows ``corrupt`` with its file)
  unclear    an ``Error:`` line, but not naming what it must (the path, the fix)
  traceback  a Python traceback
  silent     exit 0 where an error was due, or a wrong result (e.g. ``fresh`` after an edit)
  lost       a user's file was replaced or deleted
  hang       the command ran past the timeout

Prints one line per case that is not clear / correct and the counts per category; exit 1 unless every
case is clear or correct.
"""
from __future__ import annotations

import argparse
import errno
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
D = REPO / "tests" / "broken_inputs"
TINY = REPO / "configs" / "tiny.yaml"


# ------------------------------------------------------------------------------------------ the child process

def _patch(name: str) -> None:
    """Inject one fault into this process before the CLI runs."""
    if name == "none":
        return
    if name == "npz_enospc":                  # a full disk while the world's frames are written
        from neurocs.synth import world

        def full(path, arrays):
            raise OSError(errno.ENOSPC, "No space left on device")
        world.write_npz = full
    elif name == "png_enospc":
        from neurocs.data import kitti

        def full(path, array):
            raise OSError(errno.ENOSPC, "No space left on device")
        kitti.write_png = full
    elif name in ("world_rename_erofs", "world_rename_ebusy"):   # --out on a read-only mount point
        real = os.replace
        code = errno.EROFS if name == "world_rename_erofs" else errno.EBUSY

        def replace(src, dst):
            if str(src).endswith(".partial"):                      # the world's final rename only
                raise OSError(code, os.strerror(code), str(dst))
            return real(src, dst)
        os.replace = replace
    elif name == "torch_ckpt_full":           # torch's own zip writer failing on a full disk
        import torch
        real = torch.save

        def save(obj, f, *a, **k):
            if "checkpoint" in str(f):
                raise RuntimeError("[enforce fail at inline_container.cc:603] . PytorchStreamWriter failed writing "
                                   "file data/0: file write failed")
            return real(obj, f, *a, **k)
        torch.save = save
    elif name == "model_enospc":              # a full disk when the final model is written
        import torch
        real = torch.save

        def save(obj, f, *a, **k):
            if str(f).split("/")[-1].startswith(".model.pt"):
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(obj, f, *a, **k)
        torch.save = save
    elif name in ("text_enospc", "text_erofs", "text_eacces"):   # every Path.write_text of the run
        code = {"text_enospc": errno.ENOSPC, "text_erofs": errno.EROFS, "text_eacces": errno.EACCES}[name]

        def write_text(self, *a, **k):
            raise OSError(code, os.strerror(code))
        Path.write_text = write_text
    elif name == "metrics_enospc":            # the metrics log's append fails
        import builtins
        real_open = builtins.open

        def opener(file, mode="r", *a, **k):
            if str(file).endswith("metrics.jsonl") and "a" in mode:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_open(file, mode, *a, **k)
        builtins.open = opener
    else:
        raise SystemExit(f"unknown patch {name}")


def child(argv: list[str]) -> None:
    patch, args = argv[0], argv[1:]
    _patch(patch)
    from neurocs.run.cli import main
    main(args, prog_name="neurocs-pipeline")


# ------------------------------------------------------------------------------------------ cases

@dataclass
class Case:
    name: str
    category: str
    args: Callable[[Path], list[str]]          # CLI arguments, given the case's folder
    expect: str = "error"                      # "error" or "ok"
    needles: Callable[[Path], list[str]] = lambda t: []   # what the Error line (or output, for "ok") must hold
    setup: Callable[[Path], None] = lambda t: None
    check: Callable[[Path, str], str] | None = None        # after the run: "" or what is wrong (e.g. "lost")
    patch: str = "none"
    cwd: Callable[[Path], Path] | None = None
    timeout: float | None = None


CASES: list[Case] = []


def case(*a, **k):
    CASES.append(Case(*a, **k))


def _w(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


# --- config mistakes
PIPELINE = (REPO / "pipeline.yaml").read_text()
KEY_LINES = [i for i, line in enumerate(PIPELINE.splitlines()) if line.strip() and not line.lstrip().startswith("#")
             and ":" in line and not line.lstrip().startswith("-")]


def _dup(i):
    lines = PIPELINE.splitlines()
    lines.insert(i + 1, lines[i])
    return "\n".join(lines) + "\n"


for i in KEY_LINES:
    case(f"config: line {i + 1} given twice ({PIPELINE.splitlines()[i].strip()[:30]})", "config",
         lambda t: ["config", "--config", str(t / "c.yaml")],
         needles=lambda t, i=i: [f"{t / 'c.yaml'}:{i + 2}:", "given twice"],
         setup=lambda t, i=i: _w(t / "c.yaml", _dup(i)))
for text, label in (("", "empty"), ("\n\n  \n", "blank lines"), ("# a comment\n# another\n", "comments only"),
                    ("---\n...\n", "document markers only"), ("~\n", "null"), ("null\n", "null word")):
    for cmd in (["config"], ["status"], ["run", "--stages", "1"]):
        case(f"config: {label} file, {cmd[0]}", "config", lambda t, cmd=cmd: cmd + ["--config", str(t / "e.yaml")],
             needles=lambda t: [f"{t / 'e.yaml'}: the config "], setup=lambda t, text=text: _w(t / "e.yaml", text))
for text, needle in (("stage3:\n  epochs: [1\n", ":3: not valid YAML"), ("- a\n- b\n", "top level must be a mapping"),
                     ("stage3:\n  epochs: abc\n", "stage3.epochs: expected an integer"),
                     ("stage3:\n  epoch: 3\n", "unknown key 'stage3.epoch'"),
                     ("run:\n  seed: -3\n", "run.seed = -3: must be >= 0"),
                     ("synth:\n  seed: -1\n", "synth.seed = -1: must be >= 0"),
                     ("synth:\n  frames: 100000000\n", "synth.frames = 100000000: must be in 1..1,000,000"),
                     ("stage1:\n  levels: {a: 1}\n", "stage1.levels: expected a list"),
                     ("stage3:\n  lr: !!binary aGk=\n", "stage3.lr: expected a number"),
                     ("run:\n  name: 2020-01-01\n", "run.name: expected a string"),
                     ("stage3: {epochs: 1, epochs: 2}\n", ":1: not valid YAML: key 'epochs' given twice"),
                     ("stage3:\n  epochs: 2\n---\nstage3:\n  epochs: 3\n", "not valid YAML"),
                     ("stage3:\n\tepochs: 2\n", ":2: not valid YAML")):
    case(f"config: {needle}", "config", lambda t: ["config", "--config", str(t / "c.yaml")],
         needles=lambda t, n=needle: [str(t / "c.yaml"), n], setup=lambda t, x=text: _w(t / "c.yaml", x))
case("config: ~ in --config", "paths", lambda t: ["config", "--config", "~/c.yaml"], expect="ok",
     needles=lambda t: ["epochs: 3"], setup=lambda t: _w(t / "c.yaml", "stage3:\n  epochs: 3\n"))
case("config: ~ in --config before the command", "paths", lambda t: ["--config", "~/c.yaml", "config"], expect="ok",
     needles=lambda t: ["epochs: 3"], setup=lambda t: _w(t / "c.yaml", "stage3:\n  epochs: 3\n"))
case("config: missing ~ config", "paths", lambda t: ["config", "--config", "~/none.yaml"],
     needles=lambda t: [f"{t / 'none.yaml'}: config file not found"])
for seed in ("-1", "-5", "-100000"):
    case(f"synth --seed {seed}", "synth", lambda t, s=seed: ["synth", "--out", str(t / "w"), "--frames", "2", "--seed", s],
         needles=lambda t, s=seed: [f"synth.seed = {s}: must be >= 0", "--seed"],
         check=lambda t, out: "left a folder" if any(t.iterdir()) else "")
for n in ("100000000", "1000001", "0", "-3"):
    case(f"synth --frames {n}", "synth", lambda t, n=n: ["synth", "--out", str(t / "w"), "--frames", n],
         needles=lambda t, n=n: [f"synth.frames = {n}: must be in 1..1,000,000"], timeout=30,
         check=lambda t, out: "left a folder" if any(t.iterdir()) else "")
case("run --set run.seed=-2", "config", lambda t: ["run", "--set", "run.seed=-2", "--set", f"run.runs_dir={t}"],
     needles=lambda t: ["run.seed = -2: must be >= 0"])


# --- eval mistakes
def _eval_tree(t: Path, result: str | None, n: int = 3) -> None:
    for i in range(n):
        _w(t / "label_2" / f"{i:06d}.txt", (D / "clean_label.txt").read_text())
        if result is not None:
            _w(t / "res" / f"{i:06d}.txt", result)


EVAL = lambda t: ["eval", "--labels", str(t / "label_2"), "--results", str(t / "res")]  # noqa: E731
case("eval: all result files empty", "eval", EVAL, needles=lambda t: [f"{t / 'res'}: the results hold no object", "--allow-empty"],
     setup=lambda t: _eval_tree(t, ""))
case("eval: all empty with --allow-missing", "eval", lambda t: EVAL(t) + ["--allow-missing"],
     needles=lambda t: ["the results hold no object"], setup=lambda t: _eval_tree(t, ""))
case("eval: no result files, --allow-missing", "eval", lambda t: EVAL(t) + ["--allow-missing"],
     needles=lambda t: ["no frame has a result file"], setup=lambda t: (_eval_tree(t, None), (t / "res").mkdir()))
case("eval: empty results meant (--allow-empty)", "eval", lambda t: EVAL(t) + ["--allow-empty"], expect="ok",
     needles=lambda t: ["AP40"], setup=lambda t: _eval_tree(t, ""))
case("eval: blank lines only", "eval", EVAL, needles=lambda t: ["the results hold no object"],
     setup=lambda t: _eval_tree(t, "\n \n\t\n"))
CLEAN_RES = (D / "clean_result.txt").read_text()
for row in (1, 3):
    for field_no, fname in ((9, "h"), (10, "w"), (11, "l")):
        for value in ("-1.65", "0.00", "0", "-0.01", "nan", "inf", "-inf"):
            def res(row=row, field_no=field_no, value=value):
                rows = CLEAN_RES.splitlines()
                parts = rows[row - 1].split()
                parts[field_no - 1] = value
                rows[row - 1] = " ".join(parts)
                return "\n".join(rows) + "\n"
            needle = "is not finite" if "inf" in value or "nan" in value else "a box size must be > 0"
            case(f"eval: row {row} {fname} = {value}", "eval", EVAL,
                 needles=lambda t, row=row, f=field_no, n=needle: [f"{t / 'res' / '000001.txt'}:{row}: field {f}", n],
                 setup=lambda t, r=res: (_eval_tree(t, CLEAN_RES), _w(t / "res" / "000001.txt", r())))
case("eval: every size negated", "eval", EVAL, needles=lambda t: [f"{t / 'res' / '000000.txt'}:1: field 9"],
     setup=lambda t: _eval_tree(t, "".join(" ".join(p if i not in (8, 9, 10) else "-" + p for i, p in enumerate(r.split())) + "\n"
                                           for r in CLEAN_RES.splitlines())))
case("eval: ~ in --labels / --results / --split / --json", "paths",
     lambda t: ["eval", "--labels", "~/label_2", "--results", "~/res", "--split", "~/split.txt", "--json", "~/ap.json"],
     expect="ok", needles=lambda t: ["AP40"], setup=lambda t: (_eval_tree(t, CLEAN_RES), _w(t / "split.txt", "000000\n")),
     check=lambda t, out: "" if (t / "ap.json").is_file() else "no ap.json")
case("eval: ~ labels missing", "paths", lambda t: ["eval", "--labels", "~/nolabels", "--results", "~/res"],
     needles=lambda t: ["nolabels"], setup=lambda t: _eval_tree(t, CLEAN_RES))
case("eval: results of another class", "eval", EVAL, needles=lambda t: ["none of class Car"],
     setup=lambda t: _eval_tree(t, CLEAN_RES.replace("Car", "Pedestrian")))
case("eval: wrong --class", "eval", lambda t: EVAL(t) + ["--class", "Cyclist"], needles=lambda t: ["no Cyclist object"],
     setup=lambda t: _eval_tree(t, CLEAN_RES))


# --- outputs that must not replace a user's file
def _user_file(p: Path, text="the user's file") -> None:
    _w(p, text)


def _kept(p_rel: str, text="the user's file"):
    return lambda t, out: "" if (t / p_rel).is_file() and (t / p_rel).read_text() == text else "lost"


for opt, name in (("--json", "ap.json"), ("--pr", "pr.png")):
    case(f"eval {opt} onto a user's file", "outputs", lambda t, o=opt, n=name: EVAL(t) + [o, str(t / n)],
         needles=lambda t, n=name: [f"{t / n}: exists and was not written by this command", "--force"],
         setup=lambda t, n=name: (_eval_tree(t, CLEAN_RES), _user_file(t / n)), check=_kept(name))
    case(f"eval {opt} onto a folder", "outputs", lambda t, o=opt: EVAL(t) + [o, str(t / "dir")],
         needles=lambda t: [str(t / "dir")], setup=lambda t: (_eval_tree(t, CLEAN_RES), (t / "dir").mkdir()))
case("eval --json and --pr name one file", "outputs", lambda t: EVAL(t) + ["--json", str(t / "x"), "--pr", str(t / "x")],
     needles=lambda t: ["name the same file"], setup=lambda t: _eval_tree(t, CLEAN_RES))
case("eval --json --force replaces", "outputs", lambda t: EVAL(t) + ["--json", str(t / "ap.json"), "--force"], expect="ok",
     needles=lambda t: ["AP40"], setup=lambda t: (_eval_tree(t, CLEAN_RES), _user_file(t / "ap.json")))


def _label_h5(path: Path) -> None:
    import numpy as np
    from neurocs.data.labels_h5 import create_label_file, mark_complete
    f = create_label_file(path, 2, 16, "train", "k", "")
    f["frame_id"][:] = [b"000000", b"000001"]
    f["nocs"][:] = np.random.default_rng(0).uniform(-0.5, 0.5, (2, 16, 16, 3)).astype(np.float16)
    f["occupancy"][:] = 1
    f["mask"][:] = 1
    f["box"][:] = [1.5, 1.6, 3.9, 0, 1.7, 10, 0]
    f["done"][:] = True
    mark_complete(f)
    f.close()


for what, fname in (("--instance 0", "labels_train_inst0.ply"), ("--instance 0", "labels_train_inst0_box.ply"),
                    ("--instance 1", "labels_train_inst1.ply"), ("--frame 000001", "labels_train_frame000001.ply")):
    case(f"inspect {what} --out onto a user's {fname}", "outputs",
         lambda t, w=what: ["inspect", str(t / "labels_train.h5"), *w.split(), "--out", str(t / "ply")],
         needles=lambda t, n=fname: [f"{t / 'ply' / n}: exists and was not written by this command"],
         setup=lambda t, n=fname: (_label_h5(t / "labels_train.h5"), _user_file(t / "ply" / n)), check=_kept(f"ply/{fname}"))
case("inspect beside FILE onto a user's file", "outputs", lambda t: ["inspect", str(t / "labels_train.h5")],
     needles=lambda t: ["labels_train_inst0.ply: exists"],
     setup=lambda t: (_label_h5(t / "labels_train.h5"), _user_file(t / "labels_train_inst0.ply")),
     check=_kept("labels_train_inst0.ply"))
case("inspect ~ FILE and ~ --out", "paths", lambda t: ["inspect", "~/labels_train.h5", "--out", "~/ply"], expect="ok",
     needles=lambda t: ["point cloud"], setup=lambda t: _label_h5(t / "labels_train.h5"),
     check=lambda t, out: "" if (t / "ply" / "labels_train_inst0.ply").is_file() else "no ply")
case("inspect a damaged artifact file", "cache", lambda t: ["inspect", str(t / "a" / "stage2_labels" / "k" / "labels_train.h5")],
     needles=lambda t: ["labels_train.h5: its size or SHA-256 differs", "--stages 2 --force"],
     setup=lambda t: _damaged_h5_artifact(t))
for ext in (".md", ".json"):
    case(f"ablate --out onto a user's {ext}", "outputs", lambda t: ["ablate", "--rows", "M", "--out", str(t / "notes")],
         needles=lambda t, e=ext: [f"{t / ('notes' + e)}: exists and was not written by this command"],
         setup=lambda t, e=ext: _user_file(t / f"notes{e}"), check=_kept(f"notes{ext}"))


def _damaged_h5_artifact(t: Path) -> None:
    from neurocs.run.cache import file_records
    a = t / "a" / "stage2_labels" / "k"
    a.mkdir(parents=True)
    _label_h5(a / "labels_train.h5")
    (a / "manifest.json").write_text(json.dumps({"files": file_records(a)}))
    with open(a / "labels_train.h5", "r+b") as f:
        f.seek(-1, 2)
        f.write(b"\x07")


# --- synth: paths and faults
SYNTH = lambda t, *a: ["synth", "--set", "synth.workers=1", "--out", str(t / "w"), "--frames", "1", *a]  # noqa: E731
case("synth onto a user's folder", "synth", lambda t: SYNTH(t), needles=lambda t: ["not a synthetic world"],
     setup=lambda t: _user_file(t / "w" / "mine.txt"), check=_kept("w/mine.txt"))
case("synth --force onto a user's folder", "synth", lambda t: SYNTH(t, "--force"), needles=lambda t: ["not a synthetic world"],
     setup=lambda t: _user_file(t / "w" / "mine.txt"), check=_kept("w/mine.txt"))
case("synth onto a user's file", "synth", lambda t: SYNTH(t), needles=lambda t: [str(t / "w"), "is a file"],
     setup=lambda t: _user_file(t / "w"), check=_kept("w"))
case("synth onto its own world", "synth", lambda t: SYNTH(t), needles=lambda t: ["already holds a world", "--force"],
     setup=lambda t: _w(t / "w" / "world.json", json.dumps({"generator_version": "synth-2"})))
case("synth --force onto its own world", "synth", lambda t: SYNTH(t, "--force"), expect="ok",
     needles=lambda t: ["world written"], setup=lambda t: _w(t / "w" / "world.json", json.dumps({"generator_version": "x"})))
case("synth onto a foreign .partial", "synth", lambda t: SYNTH(t), needles=lambda t: [".w.partial: exists but was not made"],
     setup=lambda t: _user_file(t / ".w.partial" / "mine.txt"), check=_kept(".w.partial/mine.txt"))
case("synth --out under /proc", "synth", lambda t: ["synth", "--out", "/proc/neurocs_probe/w", "--frames", "1"],
     needles=lambda t: ["/proc/neurocs_probe/w: cannot write a world there"])
case("synth --out ~", "paths", lambda t: ["synth", "--set", "synth.workers=1", "--out", "~/w", "--frames", "1"],
     expect="ok", needles=lambda t: ["world written"], cwd=lambda t: t / "sub", setup=lambda t: (t / "sub").mkdir(),
     check=lambda t, out: "" if (t / "w" / "world.json").is_file() else "no world")
for patch, needle in (("npz_enospc", "No space left on device: free space there"),
                      ("png_enospc", "No space left on device: free space there"),
                      ("world_rename_erofs", "Read-only file system: choose a writable folder"),
                      ("world_rename_ebusy", "Device or resource busy")):
    case(f"synth with {patch}", "faults", lambda t: SYNTH(t), needles=lambda t, n=needle: [str(t / "w"), n], patch=patch,
         check=lambda t, out: "a .partial was left" if (t / ".w.partial").exists() else "")
    case(f"synth rerun after {patch}", "faults", lambda t: SYNTH(t), expect="ok", needles=lambda t: ["world written"],
         setup=lambda t, p=patch: subprocess.run([sys.executable, __file__, "--child", p, *SYNTH(t)], capture_output=True,
                                                 timeout=300))


# --- the cache on a KITTI root with published stand-in artifacts
def _kitti_root(t: Path) -> Path:
    import numpy as np
    from neurocs.data import kitti as K
    from neurocs.data.kins import write_kins_json
    from neurocs.synth.calib import kitti_calib
    root = t / "kitti"
    tr = root / "training"
    for i in range(4):
        fid = f"{i:06d}"
        K.write_png(tr / "image_2" / f"{fid}.png", np.zeros((8, 8, 3), np.uint8))
        _w(tr / "label_2" / f"{fid}.txt", (D / "clean_label.txt").read_text())
        K.write_calib(tr / "calib" / f"{fid}.txt", kitti_calib())
        K.write_png(tr / "instance_2" / f"{fid}.png", np.zeros((8, 8), np.uint8))
        K.write_png(tr / "depth_dense" / f"{fid}.png", np.zeros((8, 8), np.uint16))
        (tr / "velodyne").mkdir(parents=True, exist_ok=True)
        (tr / "velodyne" / f"{fid}.bin").write_bytes(b"\x00" * 16)
    write_kins_json(tr / "kins" / "instances.json", [])
    _w(root / "ImageSets" / "train.txt", "000000\n000001\n")
    _w(root / "ImageSets" / "val.txt", "000002\n000003\n")
    for sp in ("train", "val"):
        _w(root / "detections" / sp / "000002.txt", CLEAN_RES)
    return root


def _kargs(t: Path, *more) -> list[str]:
    return ["--set", "dataset.kind=kitti", "--set", f"dataset.root={t / 'kitti'}", "--set", f"run.runs_dir={t / 'runs'}",
            "--set", "run.device=cpu", *more]


def _publish_all(t: Path, over=()) -> None:
    """Stand-in artifacts of all four stages under their real keys (what `run` would have published)."""
    from neurocs.run.cache import ArtifactStore
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import (DataSource, _manifest, dump_config, detections_identity, discover_stages,
                                  kitti_identity, stage_data_inputs, stage_keys, to_plain)
    _kitti_root(t)
    a = _kargs(t, *over)
    cfg = load_config(None, a[1::2])
    st = discover_stages()
    root = Path(cfg.dataset.root)
    ident = kitti_identity(root, cfg)
    data = DataSource(root, root / "detections", ident, False, detections_identity(cfg))
    di = stage_data_inputs(cfg, st, root)
    keys = stage_keys(cfg, st, ident, data.detections_identity, di)
    store = ArtifactStore(cfg.run.runs_dir, cfg.run.name)
    for n, spec in st.items():
        ref = store.ref(n, keys[n])
        work = store.begin(ref)
        (work / "model.pt").write_bytes(os.urandom(4096))
        ins = {u: store.ref(u, keys[u]).path for u in spec.inputs(cfg)}
        store.publish(ref, _manifest(spec, cfg, ref, keys, ins, data, di, 1.0, "cpu", {}),
                      dump_config({spec.section: to_plain(getattr(cfg, spec.section))}))


def _status_says(stages_states: dict[str, str], *needles):
    """A check of `status` output: each stage's state, and the needles (e.g. the changed input)."""
    def check(t, out):
        for name, state in stages_states.items():
            line = next((l for l in out.splitlines() if l.strip().startswith(name)), "")
            if f" {state} " not in line + " ":
                return f"silent: {name} is not {state}: {line.strip()!r}"
        for n in needles:
            if n not in out:
                return f"silent: status does not say {n!r}"
        return ""
    return check


S = ("stage1_shape", "stage2_labels", "stage3_student", "stage4_localize")


def _edit(rel: str, how: str = "text"):
    def f(t):
        p = t / "kitti" / rel
        if how == "text":
            p.write_text(p.read_text() + " \n") if p.suffix == ".txt" else p.write_bytes(p.read_bytes() + b"\x00")
        elif how == "new":
            _w(p, "")
        st = p.stat()
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 7_000_000_000))
    return f


EDITS = [
    ("a train label edited", "training/label_2/000000.txt", {s: "stale" for s in S}, "input label_2 (train)", ()),
    ("a train label touched", "training/label_2/000001.txt", {s: "stale" for s in S}, "input label_2 (train)", ()),
    ("a val label edited", "training/label_2/000002.txt", {"stage1_shape": "fresh", "stage2_labels": "fresh",
                                                          "stage3_student": "stale"}, "input label_2 (val)", ()),
    ("a train calib edited", "training/calib/000001.txt", {s: "stale" for s in S}, "input calib (train)", ()),
    ("a train image replaced", "training/image_2/000000.png", {s: "stale" for s in S}, "input image_2 (train)", ()),
    ("an instance mask replaced", "training/instance_2/000000.png", {s: "stale" for s in S}, "input instance_2 (train)", ()),
    ("the KINS json replaced", "training/kins/instances.json", {s: "stale" for s in S}, "input kins/instances.json",
     ("--set", "dataset.instance_format=kins")),
    ("velodyne edited, variant ML", "training/velodyne/000000.bin", {s: "stale" for s in S}, "input velodyne (train)",
     ("--set", "stage1.variant=ML")),
    ("velodyne edited, variant M", "training/velodyne/000000.bin", {"stage1_shape": "fresh", "stage4_localize": "stale"},
     "", ()),
    ("depth edited, variant MC", "training/depth_dense/000001.png", {s: "stale" for s in S}, "input depth_dense (train)",
     ("--set", "stage1.variant=MC")),
    ("depth edited, completion labels", "training/depth_dense/000001.png",
     {"stage1_shape": "fresh", "stage2_labels": "stale"}, "input depth_dense (train)",
     ("--set", "stage2.label_source=completion")),
    ("the train split list edited", "ImageSets/train.txt", {s: "stale" for s in S}, "input split train", ()),
    ("a detection file edited", "detections/val/000002.txt", {"stage1_shape": "fresh", "stage3_student": "fresh",
                                                            "stage4_localize": "stale"}, "detections", ()),
]
for label, rel, states, needle, over in EDITS:
    case(f"cache: {label}", "cache", lambda t, o=over: ["status", *_kargs(t, *o)], expect="ok",
         setup=lambda t, o=over, r=rel: (_publish_all(t, o), _edit(r)(t)),
         check=_status_says(states, *( [needle] if needle else [])))
case("cache: a new detections file", "cache", lambda t: ["status", *_kargs(t)], expect="ok",
     setup=lambda t: (_publish_all(t), _edit("detections/val/000003.txt", "new")(t)),
     check=_status_says({"stage1_shape": "fresh", "stage4_localize": "stale"}, "detections"))
case("cache: another detections folder", "cache",
     lambda t: ["status", *_kargs(t, "--set", f"dataset.detections={t / 'did'}")], expect="ok",
     setup=lambda t: (_publish_all(t), shutil.copytree(t / "kitti" / "detections", t / "did")),
     check=_status_says({"stage1_shape": "fresh", "stage2_labels": "fresh", "stage3_student": "fresh",
                         "stage4_localize": "stale"}, "detections"))
case("cache: nothing changed", "cache", lambda t: ["status", *_kargs(t)], expect="ok", setup=lambda t: _publish_all(t),
     check=_status_says({s: "fresh" for s in S}))


def _damage(stage: str, how: str):
    def f(t):
        _publish_all(t)
        art = next(p for p in (t / "runs" / "synthetic" / stage).iterdir() if not p.name.startswith("."))
        m = art / "model.pt"
        if how == "truncate":
            m.write_bytes(m.read_bytes()[:100])
        elif how == "alter":
            b = bytearray(m.read_bytes())
            b[10] ^= 0xFF
            m.write_bytes(bytes(b))
        elif how == "delete":
            m.unlink()
        elif how == "grow":
            m.write_bytes(m.read_bytes() + b"x")
        elif how == "manifest":
            (art / "manifest.json").write_text("{trunc")
        elif how == "unverified":
            man = json.loads((art / "manifest.json").read_text())
            del man["files"]
            (art / "manifest.json").write_text(json.dumps(man))
    return f


for num, stage in enumerate(S, 1):
    for how in ("truncate", "delete", "grow", "manifest"):
        case(f"cache: stage {num} model {how}d, status", "cache", lambda t: ["status", *_kargs(t)], expect="ok",
             setup=_damage(stage, how), check=_status_says({stage: "corrupt"}, f"--stages {num} --force",
                                                             "manifest.json" if how == "manifest" else "model.pt"))
    case(f"cache: stage {num} unverified, status", "cache", lambda t: ["status", *_kargs(t)], expect="ok",
         setup=_damage(stage, "unverified"), check=_status_says({stage: "unverified"}))
for num, stage in enumerate(S[:3], 1):
    for how in ("truncate", "alter", "delete"):
        nxt = num + 1
        case(f"cache: stage {num} model {how}d, run --stages {nxt} --force", "cache",
             lambda t, n=nxt: ["run", "--stages", str(n), "--force", *_kargs(t)],
             needles=lambda t, s=stage, n=num: [str(t / "runs" / "synthetic" / s), "model.pt", f"--stages {n} --force"],
             setup=_damage(stage, how))
    case(f"cache: stage {num} model truncated, run --stages {num}", "cache",
         lambda t, n=num: ["run", "--stages", str(n), *_kargs(t)],
         needles=lambda t, n=num: ["model.pt", f"--stages {n} --force"], setup=_damage(stage, "truncate"))


# --- faults inside a real stage run (tiny config, a 3-frame world, stage 1 for 2 steps)
def _tiny(t: Path, *more) -> list[str]:
    return ["--config", str(TINY), "--set", f"run.runs_dir={t / 'runs'}", "--set", f"dataset.root={t / 'data'}",
            "--set", "run.progress=false", "--set", "synth.frames=3", "--set", "synth.workers=1",
            "--set", "stage1.steps=2", "--set", "stage1.checkpoint_every=1", "--set", "stage1.eval_instances=1",
            "--set", "stage1.preview_instances=1", "--set", "stage1.mesh_instances=0", *more]


def _half_checkpoint(t: Path) -> None:
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import data_identity, detections_identity, discover_stages, stage_keys
    a = _tiny(t)
    cfg = load_config(str(TINY), a[3::2])
    key = stage_keys(cfg, discover_stages(), data_identity(cfg), detections_identity(cfg))["stage1_shape"]
    _w(t / "runs" / "tiny" / "stage1_shape" / f".{key}.partial" / "checkpoint.pt", "PK\x03\x04 half a zip")


case("stage 1: a full disk while the checkpoint is written", "faults", lambda t: [*_tiny(t), "run", "--stages", "1"],
     needles=lambda t: ["checkpoint.pt: ", "torch.save failed"], patch="torch_ckpt_full", timeout=900)
case("stage 1: a full disk while model.pt is written", "faults", lambda t: [*_tiny(t), "run", "--stages", "1"],
     needles=lambda t: ["model.pt: No space left on device: free space there"], patch="model_enospc", timeout=900)
case("stage 1: a full disk while metrics are logged", "faults", lambda t: [*_tiny(t), "run", "--stages", "1"],
     needles=lambda t: ["metrics.jsonl: No space left on device"], patch="metrics_enospc", timeout=900)
case("stage 1: a half-written resumable checkpoint", "faults", lambda t: [*_tiny(t), "run", "--stages", "1"],
     needles=lambda t: ["checkpoint.pt: unreadable resumable checkpoint", "delete it"], setup=_half_checkpoint, timeout=900)
for patch, needle in (("text_enospc", "No space left on device"), ("text_erofs", "Read-only file system"),
                      ("text_eacces", "Permission denied")):
    case(f"synth when every text write fails ({patch})", "faults", lambda t: SYNTH(t), patch=patch,
         needles=lambda t, n=needle: [str(t / "w"), n],
         check=lambda t, out: "a .partial was left" if (t / ".w.partial").exists() else "")


# ------------------------------------------------------------------------------------------ runner

def classify(c: Case, t: Path, rc: int | None, out: str) -> tuple[str, str]:
    if rc is None:
        return "hang", "timed out"
    if "Traceback (most recent call last)" in out:
        return "traceback", out.strip().splitlines()[-1][:200]
    if c.check is not None:
        problem = c.check(t, out)
        if problem.startswith("lost"):
            return "lost", problem
        if problem:
            return "silent", problem
    errors = [line for line in out.splitlines() if line.startswith("Error: ")]
    needles = c.needles(t)
    if c.expect == "ok":
        if rc != 0:
            return "silent", f"exit {rc}: {(errors or [out.strip()[-200:]])[0]}"
        missing = [n for n in needles if n not in out]
        return ("silent", f"output lacks {missing}") if missing else ("correct", "")
    if rc == 0:
        return "silent", "exit 0"
    if len(errors) != 1:
        return "unclear", f"{len(errors)} Error lines: {out.strip()[-200:]}"
    missing = [n for n in needles if n not in errors[0]]
    return ("unclear", f"lacks {missing}: {errors[0][:300]}") if missing else ("clear", "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="run the cases whose name holds this")
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--json", default="")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    chosen = [c for c in CASES if a.only in c.name]
    counts: dict[str, int] = {}
    rows = []
    t_all = time.time()
    for i, c in enumerate(chosen, 1):
        with tempfile.TemporaryDirectory(prefix="probe") as td:
            t = Path(td)
            env = {**os.environ, "HOME": str(t), "NEUROCS_PROGRESS": "lines", "PYTHONWARNINGS": "ignore"}
            old_home = os.environ.get("HOME")
            os.environ["HOME"] = str(t)
            try:
                c.setup(t)
            finally:
                if old_home is not None:
                    os.environ["HOME"] = old_home
            t0 = time.time()
            try:
                p = subprocess.run([sys.executable, __file__, "--child", c.patch, *c.args(t)], capture_output=True,
                                   text=True, timeout=c.timeout or a.timeout, env=env,
                                   cwd=str(c.cwd(t) if c.cwd else t))
                rc, out = p.returncode, p.stdout + p.stderr
            except subprocess.TimeoutExpired as e:
                rc, out = None, (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
            outcome, why = classify(c, t, rc, out)
        counts[outcome] = counts.get(outcome, 0) + 1
        rows.append({"case": c.name, "category": c.category, "outcome": outcome, "detail": why,
                     "seconds": round(time.time() - t0, 1)})
        if outcome not in ("clear", "correct") or a.verbose:
            print(f"[{i}/{len(chosen)}] {outcome:9s} {c.name}: {why}", flush=True)
    by_cat: dict[str, dict[str, int]] = {}
    for r in rows:
        by_cat.setdefault(r["category"], {}).setdefault(r["outcome"], 0)
        by_cat[r["category"]][r["outcome"]] += 1
    print(f"\n{len(chosen)} cases in {time.time() - t_all:.0f} s")
    for cat, cc in sorted(by_cat.items()):
        print(f"  {cat:8s} " + ", ".join(f"{k} {v}" for k, v in sorted(cc.items())))
    print("  total    " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    if a.json:
        Path(a.json).write_text(json.dumps({"counts": counts, "by_category": by_cat, "cases": rows}, indent=1))
    return 0 if set(counts) <= {"clear", "correct"} else 1


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2:])
    else:
        sys.exit(main())
