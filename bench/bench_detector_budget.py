"""The simulated base detector's error budget beside the published figures it is calibrated to.

For each world (default: synth.seed 0 and 1, the default 200 frames; generated on first use, ~1.5 min
each) it reads the val split's labels and the detector's results and prints (neurocs.synth.budget):
the oracle-swap table as lifts over the base AP (MonoDLE Table 1), the depth MAE per distance bin
(MonoUNI Table 7), the size error per dimension, the score's rank correlation with 3D IoU, 2D AP / AOS,
and the train-split optimism (the same figures on the train split, where the detector "trained", and
the ratio of the detector's robust depth variance on train to val, which a calibration on train would
carry into pnp_fusion_ivw). Each figure is given for the world's actual detections and as mean +- sd
over ``--detector-seeds`` more draws of the same noise model (the spread of one world's 100 val frames).

    .venv/bin/python bench/bench_detector_budget.py [--worlds 0 1] [--detector-seeds 4] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def budgets(root: Path, cfg, split: str, det_dir: Path, n_seeds: int) -> tuple[dict, list[dict]]:
    """(the actual detections' budget, budgets of n_seeds more draws) on ``split``."""
    from neurocs.synth.budget import error_budget, read_split
    from neurocs.synth.calib import kitti_calib
    from neurocs.synth.detector import detect_frame
    P2 = kitti_calib().P2
    gt, dt = read_split(root, det_dir, split)
    actual = error_budget(gt, dt, P2)
    factor = cfg.detector.train_noise_factor if split == "train" else 1.0
    draws = []
    for k in range(1, n_seeds + 1):
        rng_of = (lambda f: np.random.default_rng([cfg.seed + cfg.detector.seed_offset + 1000 * k, int(f)]))
        dk = {f: detect_frame(gt[f], P2, cfg.detector, rng_of(f), cfg.camera_height, factor) for f in gt}
        draws.append(error_budget(gt, dk, P2))
    return actual, draws


def _get(b: dict, path: str) -> float:
    for k in path.split("."):
        b = b[k]
    return float(b)


ROWS = [  # (label, path in the budget, published target or None, what the target is)
    ("AP40 3D Moderate (base)", "ap3d_moderate", (15.0, 20.0), "15-20 (DID-M3D: 16.12 paper, 17.07 ckpt)"),
    ("lift: GT depth", "swap_lift.depth", "depth", "MonoDLE T1: 38.01 / 11.12"),
    ("lift: GT projected centre", "swap_lift.center", "center", "MonoDLE T1: 23.90 / 11.12 (text 18.97)"),
    ("lift: GT 3D location", "swap_lift.location", "location", "MonoDLE T1: 78.84 / 11.12 (cannot hold: see below)"),
    ("GT location / GT depth", "location_over_depth", "loc_over_depth", "MonoDLE T1: 78.84 / 38.01"),
    ("lift: GT size", "swap_lift.size", "size", "MonoDLE T1: 11.96 / 11.12"),
    ("lift: GT orientation", "swap_lift.yaw", "yaw", "MonoDLE T1: 11.88 / 11.12"),
    ("all true but depth (AP)", "all_but.depth", None, "MonoDLE T1 right: 25.25 (of 99.97)"),
    ("all true but proj. centre (AP)", "all_but.center", None, "MonoDLE T1 right: 46.33 (of 99.97)"),
    ("all true but size (AP)", "all_but.size", None, "MonoDLE T1 right: 80.50 (of 99.97)"),
    ("all true but orientation (AP)", "all_but.yaw", None, "MonoDLE T1 right: 70.89 (of 99.97)"),
    ("depth MAE 0-20 m", "depth_mae.0-20", 0, "MonoUNI T7 GUPNet/DEVIANT 0.45/0.40"),
    ("depth MAE 20-40 m", "depth_mae.20-40", 1, "MonoUNI T7 1.10/1.09"),
    ("depth MAE 40+ m", "depth_mae.40-inf", 2, "MonoUNI T7 1.85/1.80"),
    ("depth MAE all", "depth_mae.all", 3, "MonoUNI T7 0.89/0.87"),
    ("size |rel err| median h", "size.h.median_abs_rel", None, "KITTI spread order l > h > w (11.0/9.0/6.3 %)"),
    ("size |rel err| median w", "size.w.median_abs_rel", None, ""),
    ("size |rel err| median l", "size.l.median_abs_rel", None, ""),
    ("Spearman(score, 3D IoU) all", "score_iou_spearman", None, "none published (our choice)"),
    ("Spearman(score, 3D IoU) matched", "score_iou_spearman_matched", None, ""),
    ("2D AP40 Moderate", "ap_bbox_moderate", None, ""),
    ("AOS Moderate", "aos_moderate", None, ""),
]


def target_value(key):
    from neurocs.synth.budget import TARGET_DEPTH_MAE, TARGET_LIFT, TARGET_LOCATION_OVER_DEPTH
    if isinstance(key, tuple) or key is None:
        return key
    if key == "loc_over_depth":
        return TARGET_LOCATION_OVER_DEPTH
    if isinstance(key, int):
        return TARGET_DEPTH_MAE[key]
    return TARGET_LIFT[key]


def verdict(v: float, target) -> str:
    if target is None:
        return ""
    if isinstance(target, tuple):
        return "ok" if target[0] <= v <= target[1] else "OUT"
    return "ok" if abs(v / target - 1) <= 0.25 else "OUT"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[0, 1], help="synth.seed of each world")
    ap.add_argument("--detector-seeds", type=int, default=4, help="more draws of the noise model per world")
    ap.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "detector_budget.json")
    args = ap.parse_args(argv)
    from neurocs.run.config import load_config
    from neurocs.run.pipeline import prepare_data
    from neurocs.synth.detector import detector_identity

    out = {"worlds": {}}
    for w in args.worlds:
        cfg = load_config(REPO / "pipeline.yaml", [f"synth.seed={w}", f"dataset.root={REPO / 'data' / 'synthetic'}"])
        data = prepare_data(cfg, progress=True)
        rec = {"root": str(data.root), "detector_identity": detector_identity(cfg.synth)}
        for split in ("val", "train"):
            actual, draws = budgets(data.root, cfg.synth, split, data.detections, args.detector_seeds)
            rec[split] = {"actual": actual, "draws": draws}
        out["worlds"][str(w)] = rec
        print(f"\n== world synth.seed={w} ({data.root.name}), val split: actual detections | mean +- sd over "
              f"{args.detector_seeds} more detector draws | target | published")
        for label, path, tkey, pub in ROWS:
            a = _get(rec["val"]["actual"], path)
            d = np.array([_get(b, path) for b in rec["val"]["draws"]])
            t = target_value(tkey)
            ts = (f"{t[0]:g}-{t[1]:g}" if isinstance(t, tuple) else (f"{t:.3g}" if t is not None else ""))
            print(f"  {label:<34} {a:8.3f} | {d.mean():8.3f} +- {d.std(ddof=1) if len(d) > 1 else 0:6.3f} | "
                  f"{ts:>8} {verdict(d.mean(), t):>3} | {pub}")
        tr, va = rec["train"]["actual"], rec["val"]["actual"]
        opt = {"depth_mae_all": tr["depth_mae"]["all"] / va["depth_mae"]["all"],
               "ap3d_moderate": tr["ap3d_moderate"] / max(va["ap3d_moderate"], 1e-9)}
        rec["train_optimism"] = opt
        print(f"  train split (the detector's 'training' frames, train_noise_factor = "
              f"{cfg.synth.detector.train_noise_factor}): depth MAE {tr['depth_mae']['all']:.3f} m = "
              f"{opt['depth_mae_all']:.2f}x val's, AP40 3D Mod {tr['ap3d_moderate']:.2f} = {opt['ap3d_moderate']:.2f}x val's; "
              f"a detector variance calibrated there is ~{opt['depth_mae_all'] ** 2:.2f}x val's "
              f"(stage4.detector_calibration = crossfit calibrates on the other half of val instead)")
    print("\nThe gross location lift (MonoDLE 7.09x) cannot hold beside a base AP of 15-20 (7.09 x 15 > 100; "
          "MonoDLE's baseline is 11.12): its two factors, GT depth and GT location / GT depth, are the targets.")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
