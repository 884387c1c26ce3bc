"""Generate the synthetic KITTI-format world (see neurocs/synth/__init__.py for the layout).

Every frame is generated from its own random streams ``default_rng([seed, frame_index, stream])``, so
the output does not depend on the number of worker processes, and the same config gives byte-identical
files (PNGs via OpenCV, npz written with fixed zip timestamps, json with fixed key order).
"""
from __future__ import annotations

import functools
import io
import json
import multiprocessing as mp
import operator
import os
import shutil
import zipfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neurocs import geometry as G
from neurocs.data import kitti as K
from neurocs.configs.synth import SynthConfig
from neurocs.utils.errors import os_error_message, os_error_reason, with_filename
from neurocs.data.kins import rle_encode, write_kins_json
from neurocs.synth import render as R
from neurocs.synth.calib import IMAGE_H, IMAGE_W, kitti_calib, lidar_pose
from neurocs.synth.identity import GENERATOR_VERSION, content_config, world_identity  # noqa: F401 (re-exported)
from neurocs.synth.scene import sample_layout

# occlusion level from the visible fraction of the unoccluded (amodal) mask: >= 0.8 -> 0, >= 0.4 -> 1, else 2
OCCLUSION_THRESHOLDS = (0.8, 0.4)
def frame_ids(cfg: SynthConfig) -> list[str]:
    return [f"{i:06d}" for i in range(cfg.frames)]


def split_ids(cfg: SynthConfig) -> tuple[list[str], list[str]]:
    """(train, val): a seeded permutation; val gets round(frames * val_fraction) frames."""
    ids = frame_ids(cfg)
    perm = np.random.default_rng([cfg.seed, 99]).permutation(len(ids))
    n_val = int(round(len(ids) * cfg.val_fraction))
    val = sorted(ids[i] for i in perm[:n_val])
    train = sorted(ids[i] for i in perm[n_val:])
    return train, val


@functools.lru_cache(maxsize=1)
def _pixel_rays() -> tuple[np.ndarray, np.ndarray]:
    """(origin [3], dirs [H*W, 3]) through the pixel centres of image 2 (read-only)."""
    P2 = kitti_calib().P2
    v, u = np.mgrid[0:IMAGE_H, 0:IMAGE_W]
    o, d = G.pixel_rays_cam(np.stack([u, v], -1).reshape(-1, 2).astype(np.float64), P2)
    d.setflags(write=False)
    return o, d


def write_npz(path: Path, arrays: dict) -> None:
    """Deterministic compressed npz (fixed zip timestamps), written atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with zipfile.ZipFile(tmp, "w") as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            zi = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            zf.writestr(zi, buf.getvalue(), compress_type=zipfile.ZIP_DEFLATED, compresslevel=1)
    os.replace(tmp, path)


@dataclass
class FrameResult:
    """What a worker hands back about one frame."""
    frame_id: str
    kins: list        # [(row, bbox, visible rle, amodal rle, layer)]
    n_cars: int       # labelled cars
    n_rows: int       # label rows
    n_points: int     # Lidar points
    n_rays: int       # rays cast (camera, shadows, Lidar, amodal)


class SynthConfigError(ValueError):
    """A synthetic-world config value is out of range; the message names the field."""


def validate_config(cfg: SynthConfig) -> None:
    """Raise SynthConfigError (a ValueError) naming the field when the config cannot describe a world."""
    checks = [
        ("frames", 1 <= cfg.frames <= 1_000_000, "must be in 1..1,000,000 (KITTI frame ids have 6 digits)"),
        ("seed", cfg.seed >= 0, "must be >= 0"),
        ("val_fraction", 0.0 <= cfg.val_fraction <= 1.0, "must be in [0, 1]"),
        ("cars_min", 0 <= cfg.cars_min <= cfg.cars_max, "must satisfy 0 <= cars_min <= cars_max"),
        ("dist_min", 0.5 < cfg.dist_min < cfg.dist_max, "must satisfy 0.5 < dist_min < dist_max"),
        ("lanes_each_way", cfg.lanes_each_way >= 1, "must be >= 1"),
        ("lidar_beams", cfg.lidar_beams >= 1, "must be >= 1"),
        ("lidar_az_step", cfg.lidar_az_step > 0, "must be > 0"),
        ("lidar_elev_min", cfg.lidar_elev_min < cfg.lidar_elev_max, "must be below lidar_elev_max"),
        ("completion_edge_px", cfg.completion_edge_px >= 0, "must be >= 0"),
        ("workers", cfg.workers >= 1, "must be >= 1"),
        ("detector.detect_prob", 0.0 <= cfg.detector.detect_prob <= 1.0, "must be in [0, 1]"),
        ("detector.depth_tail_prob", 0.0 <= cfg.detector.depth_tail_prob <= 1.0, "must be in [0, 1]"),
        ("detector.train_noise_factor", cfg.detector.train_noise_factor > 0, "must be > 0"),
    ]
    bad = [f"synth.{k} = {operator.attrgetter(k)(cfg)}: {msg}" for k, ok, msg in checks if not ok]
    if bad:
        raise SynthConfigError("invalid synthetic-world config: " + "; ".join(bad))


def _occlusion_level(frac: float) -> int:
    return 0 if frac >= OCCLUSION_THRESHOLDS[0] else (1 if frac >= OCCLUSION_THRESHOLDS[1] else 2)


def make_frame(cfg: SynthConfig, index: int, root: Path) -> FrameResult:
    """Generate and write frame ``index`` into root/training and root/exact."""
    fid = f"{index:06d}"
    calib = kitti_calib()
    P2 = calib.P2
    origin, dirs = _pixel_rays()
    layout = sample_layout(cfg, np.random.default_rng([cfg.seed, index, 1]), P2)
    scene, gmap = R.build_scene(layout.objects)
    cam = R.render_camera(layout, scene, gmap, origin, dirs, np.random.default_rng([cfg.seed, index, 2]),
                          cfg.image_noise_std, cfg.image_blur_sigma)
    pose = lidar_pose(calib)
    ldirs = R.lidar_dirs(cfg.lidar_beams, cfg.lidar_elev_min, cfg.lidar_elev_max, cfg.lidar_az_step,
                         cfg.lidar_az_half_fov)
    pts = R.render_lidar(layout, scene, gmap, pose, ldirs, cfg, np.random.default_rng([cfg.seed, index, 3]))
    completion = R.depth_completion(cam.depth, cfg, np.random.default_rng([cfg.seed, index, 4]))

    # ---- labels: labelled objects with visible pixels, ordered near to far
    counts = np.bincount(cam.obj.ravel() + 1, minlength=len(layout.objects) + 1)[1:]
    cand = [i for i, o in enumerate(layout.objects) if o.kind != "bg" and counts[i] > 0]
    cand.sort(key=lambda i: (float(np.hypot(layout.objects[i].center[0], layout.objects[i].center[2])), i))
    dirs_img = dirs.reshape(IMAGE_H, IMAGE_W, 3)
    rows = dict(type=[], truncated=[], occluded=[], alpha=[], bbox=[], dims=[], loc=[], ry=[])
    instance = np.zeros((IMAGE_H, IMAGE_W), np.int32)
    amodal = []
    kins = []
    n_rays = 2 * IMAGE_H * IMAGE_W + len(ldirs)
    for row, i in enumerate(cand):
        o = layout.objects[i]
        loc = G.center_to_bottom_center(o.center, o.dims_hwl)
        corners = G.boxes_to_corners_cam(loc, o.dims_hwl, o.ry)
        full = G.box2d_from_corners(corners, P2)
        box = G.box2d_from_corners(corners, P2, (IMAGE_W, IMAGE_H))
        area_full = (full[2] - full[0]) * (full[3] - full[1])
        area_in = max(box[2] - box[0], 0) * max(box[3] - box[1], 0)
        trunc = float(np.clip(1 - area_in / max(area_full, 1e-9), 0, 1))
        vis = cam.obj == i
        amo = R.amodal_mask(o, origin, dirs_img, full) | vis
        n_rays += int((min(full[2], IMAGE_W - 1) - max(full[0], 0) + 1) * (min(full[3], IMAGE_H - 1) - max(full[1], 0) + 1))
        occ = _occlusion_level(vis.sum() / max(amo.sum(), 1))
        instance[vis] = row + 1
        amodal.append(amo)
        for k, v in (("type", o.label_type), ("truncated", trunc), ("occluded", occ),
                     ("alpha", float(G.alpha_from_ry(o.ry, loc[0], loc[2]))), ("bbox", box), ("dims", o.dims_hwl),
                     ("loc", loc), ("ry", o.ry)):
            rows[k].append(v)
        kins.append((row, [float(x) for x in box], rle_encode(vis), rle_encode(amo), row, o.label_type))
    labels = K.Labels.from_arrays(**rows) if cand else K.Labels()
    nocs = cam.nocs.copy()
    nocs[instance == 0] = 0  # NOCS only on labelled (visible) car pixels
    tr = root / "training"
    K.write_png(tr / "image_2" / f"{fid}.png", cam.image)
    K.write_label(tr / "label_2" / f"{fid}.txt", labels)
    K.write_calib(tr / "calib" / f"{fid}.txt", calib)
    K.write_velodyne(tr / "velodyne" / f"{fid}.bin", pts)
    K.write_depth_png(tr / "depth_dense" / f"{fid}.png", completion)
    K.write_instance_png(tr / "instance_2" / f"{fid}.png", instance)
    amo_arr = np.array(amodal, bool).reshape(len(amodal), -1) if amodal else np.zeros((0, IMAGE_H * IMAGE_W), bool)
    (root / "exact").mkdir(parents=True, exist_ok=True)
    write_npz(root / "exact" / f"{fid}.npz", {
        "shape": np.array([IMAGE_H, IMAGE_W], np.int64), "nocs": nocs, "instance": instance, "depth": cam.depth,
        "amodal_bits": np.packbits(amo_arr, axis=1)})
    n_cars = sum(1 for t in rows["type"] if t == "Car")
    return FrameResult(fid, kins, n_cars, len(cand), len(pts), n_rays)


def _worker(args):
    cfg, index, root = args
    return make_frame(cfg, index, Path(root))


class WorldPathError(ValueError):
    """The output folder of a world cannot be used (it holds foreign files, cannot be created, ...)."""


PARTIAL_MARKER = ".neurocs-synth-partial"  # written into the partial folder first: marks it as ours to delete


def _is_world(path: Path) -> bool:
    """True when ``path/world.json`` is a world file this generator wrote (its marker)."""
    try:
        return "generator_version" in json.loads((path / "world.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def _check_out_dir(out_dir: Path) -> None:
    """Refuse an out_dir that holds anything but a world this generator made (only those are replaced)."""
    if not out_dir.exists() and not out_dir.is_symlink():
        return
    if not out_dir.is_dir() or out_dir.is_symlink():
        raise WorldPathError(f"{out_dir}: exists and is not a folder; choose another output folder")
    try:
        entries = sorted(p.name for p in out_dir.iterdir())
    except OSError as e:
        raise WorldPathError(f"{out_dir}: cannot list the folder: {e.strerror}") from None
    if entries and not _is_world(out_dir):
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise WorldPathError(f"{out_dir}: holds {len(entries)} entries that are not a synthetic world ({shown}); "
                             f"a world is written only into a new or empty folder (nothing was deleted)")
    cwd = Path.cwd().resolve()
    if out_dir.resolve() in (cwd, *cwd.parents):
        raise WorldPathError(f"{out_dir}: is the working directory (or holds it); choose another output folder")


def generate_world(cfg: SynthConfig, out_dir: Path, progress: bool = True) -> None:
    """Write the whole world into out_dir (built in ``out_dir.parent/.<name>.partial``, renamed when
    complete, with ``world.json`` inside). out_dir must be new, empty or a world this generator wrote
    (then it is replaced); anything else raises :class:`WorldPathError` and nothing is deleted."""
    from neurocs.synth.detector import simulate_detections

    out_dir = Path(os.path.abspath(Path(out_dir).expanduser()))
    validate_config(cfg)
    _check_out_dir(out_dir)
    part = out_dir.parent / f".{out_dir.name}.partial"
    if part.exists() or part.is_symlink():
        if not (part / PARTIAL_MARKER).is_file() or part.is_symlink():
            raise WorldPathError(f"{part}: exists but was not made by the world generator; remove it or choose "
                                 f"another output folder")
        shutil.rmtree(part)
    try:
        (part / "training").mkdir(parents=True)
        (part / PARTIAL_MARKER).write_text("partial synthetic world: safe to delete\n")
    except OSError as e:
        if part.is_dir() and not part.is_symlink():   # made just now (it did not exist, or was ours and removed)
            shutil.rmtree(part, ignore_errors=True)
        raise WorldPathError(f"{out_dir}: cannot write a world there ({os_error_reason(e)}; it is built in "
                             f"{part.name} beside it, then renamed)") from None
    try:
        counts, rays, train, val = _write_frames(cfg, part, progress)
        simulate_detections(cfg, part, part / "detections")
        K.atomic_write_text(part / "world.json", json.dumps(
            {"identity": world_identity(cfg), "generator_version": GENERATOR_VERSION, "config": content_config(cfg),
             "counts": counts, "rays": rays}, indent=1, sort_keys=True) + "\n")
        _check_out_dir(out_dir)  # again: the folder may have changed while generating
        old = None
        if out_dir.exists() and any(out_dir.iterdir()):  # a world of ours: moved aside, deleted after the swap
            old = out_dir.parent / f".{out_dir.name}.old{os.getpid()}"
            os.replace(out_dir, old)
        try:
            os.replace(part, out_dir)  # onto a missing or empty folder: atomic, world.json inside
        except OSError:
            if old is not None:
                os.replace(old, out_dir)
            raise
    except WorldPathError:
        _remove_partial(part)
        raise
    except OSError as e:       # a full disk, a read-only folder, a mount point: nothing half-written is left
        _remove_partial(part)
        where = e.filename if getattr(e, "filename", None) and not str(e.filename).startswith(str(part)) else out_dir
        raise WorldPathError(f"{os_error_message(with_filename(e, where, True))} (writing the world {out_dir}; "
                             f"nothing was kept)") from None
    (out_dir / PARTIAL_MARKER).unlink(missing_ok=True)   # only now: until here the folder was ours to delete
    if old is not None:
        shutil.rmtree(old)


def _remove_partial(part: Path) -> None:
    """Delete a partial world folder this generator made (its marker inside), ignoring errors."""
    if part.is_dir() and not part.is_symlink() and (part / PARTIAL_MARKER).is_file():
        shutil.rmtree(part, ignore_errors=True)
    elif part.is_dir() and not part.is_symlink() and not any(part.iterdir()):
        part.rmdir()


def _write_frames(cfg: SynthConfig, part: Path, progress: bool) -> tuple[dict, int, list[str], list[str]]:
    """Generate every frame into ``part``, streaming: at most a few frames per worker are in flight, and each
    frame's KINS records go to a temporary file as it is done (memory does not grow with ``cfg.frames``);
    then the splits and the KINS json. Returns (counts, rays cast, train ids, val ids)."""
    from neurocs.data.kins import write_kins_json_stream
    from neurocs.utils.progress import progress_bar as tqdm  # tqdm on a terminal, a line every N s in a log

    n = cfg.frames
    workers = max(1, min(cfg.workers, n, os.cpu_count() or 1))
    bar = tqdm(total=n, desc="synth world", unit="frame", disable=not progress)
    kins_tmp = part / ".kins-frames.jsonl"
    totals = {"cars": 0, "label_rows": 0, "lidar_points": 0, "rays": 0}
    with open(kins_tmp, "w") as out:
        def take(r: FrameResult) -> None:
            out.write(json.dumps({"image_id": int(r.frame_id), "file_name": f"{r.frame_id}.png", "height": IMAGE_H,
                                  "width": IMAGE_W, "masks": r.kins}, separators=(",", ":")) + "\n")
            totals["cars"] += r.n_cars
            totals["label_rows"] += r.n_rows
            totals["lidar_points"] += r.n_points
            totals["rays"] += r.n_rays
            bar.update()
        if workers == 1:
            for i in range(n):
                take(_worker((cfg, i, str(part))))
        else:
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(workers) as pool:
                pending: deque = deque()
                for i in range(n):       # a window of 4 frames per worker: submitted as results come back
                    pending.append(pool.apply_async(_worker, ((cfg, i, str(part)),)))
                    if len(pending) >= 4 * workers:
                        take(pending.popleft().get())
                while pending:
                    take(pending.popleft().get())
    bar.close()
    train, val = split_ids(cfg)
    K.write_split(part / "ImageSets" / "train.txt", train)
    K.write_split(part / "ImageSets" / "val.txt", val)

    def frames():
        with open(kins_tmp) as f:
            for line in f:
                fr = json.loads(line)
                fr["masks"] = [tuple(m) for m in fr["masks"]]
                yield fr
    write_kins_json_stream(part / "training" / "kins" / "instances.json", frames)
    kins_tmp.unlink()
    counts = {"frames": n, "train": len(train), "val": len(val), "cars": totals["cars"],
              "label_rows": totals["label_rows"], "lidar_points": totals["lidar_points"]}
    return counts, totals["rays"], train, val


def is_complete(root: Path, cfg: SynthConfig | None = None) -> bool:
    """True when root/world.json exists (and, with cfg, records this config's identity)."""
    p = Path(root) / "world.json"
    if not p.exists():
        return False
    if cfg is None:
        return True
    try:
        return json.loads(p.read_text()).get("identity") == world_identity(cfg)
    except (OSError, json.JSONDecodeError):
        return False
