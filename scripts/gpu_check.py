"""The GPU check's steps and its summary table (run by scripts/gpu_check.sh once a CUDA torch is in .venv).

Steps, each with a time limit (about 8 minutes of GPU time in all on one GPU):

1. the test suite's CUDA tests (``pytest -k cuda``; a CUDA test that skips on a GPU machine is a failure);
2. the tiny pipeline (configs/tiny.yaml) on ``run.device=cpu`` and on ``run.device=cuda`` side by side
   (same data, two runs folders), compared through each run's summary.json with the tolerances of
   :data:`TOLERANCES`;
3. the batched PnP on CUDA (torch backend) against the CPU numba path on the same problems;
4. one short DDP run under torchrun with NCCL on all visible GPUs (stage 3 of the tiny CUDA run, forced),
   plus an NCCL all-reduce through DistributedDataParallel;
5. stage-1 training rays/s and stage-3 training crops/s on the GPU (default pipeline.yaml sizes on a
   40-frame world, shortened: 150 stage-1 steps, 3 stage-3 epochs).

It prints one table and writes it to ``<out>.md`` (and the figures to ``<out>.json``); the exit status is
1 when any row is a MISMATCH or FAIL. The tolerances are stated, not yet validated on a GPU: the tiny
val split has 21 cars, so one car changing its match moves AP40 Moderate by about 5 points; CUDA is not
bit-exact (README, Determinism).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable

# figure -> (how to read it from a run's summary.json, absolute tolerance, what the tolerance is about)
TOLERANCES: dict[str, tuple[float, str]] = {
    "ap40_3d_moderate/base": (0.0, "the detector's own rows: must be identical"),
    "ap40_3d_moderate/oracle": (5.0, "exact NOCS through the torch PnP vs numba: one car of 21 ~ 5 AP"),
    "ap40_3d_moderate/primary": (10.0, "student NOCS (CUDA-trained student, not bit-exact): two cars of 21"),
    "stage1/occupancy_iou_val": (0.05, "IoU of the rendered silhouette"),
    "stage1/nocs_median_cm_val": (4.0, "cm"),
    "stage2/label_median_cm_train": (4.0, "cm, rendered labels against the exact NOCS"),
    "stage2/label_coverage_train": (0.02, "share of GT-mask pixels labelled"),
    "stage3/student_median_cm_val": (15.0, "cm; a 40-epoch tiny student, nondeterministic on CUDA"),
}


@dataclass
class Row:
    check: str
    cpu: str
    cuda: str
    tolerance: str
    result: str          # "ok", "MISMATCH", "FAIL" or "info"

    @property
    def bad(self) -> bool:
        return self.result in ("MISMATCH", "FAIL")


def figures(summary: dict) -> dict[str, float | None]:
    """The compared figures of one run's summary.json (neurocs.reports.report)."""
    st = {k: (v.get("manifest") or {}).get("metrics", {}) for k, v in (summary.get("stages") or {}).items()}
    ap = (summary.get("headline") or {}).get("ap40_3d_moderate") or {}
    s1, s3 = st.get("stage1_shape", {}), st.get("stage3_student", {})
    q = ((st.get("stage2_labels", {}).get("splits") or {}).get("train") or {}).get("quality_all", {}).get("rendered", {})
    ev = s1.get("eval_val") or {}
    return {"ap40_3d_moderate/base": ap.get("base"), "ap40_3d_moderate/oracle": ap.get("oracle"),
            "ap40_3d_moderate/primary": ap.get("primary"),
            "stage1/occupancy_iou_val": ev.get("mean_iou"), "stage1/nocs_median_cm_val": ev.get("nocs_median_cm"),
            "stage2/label_median_cm_train": q.get("median_cm"), "stage2/label_coverage_train": q.get("coverage"),
            "stage3/student_median_cm_val": s3.get("exact_nocs_err_cm_median")}


def _num(v) -> str:
    return "–" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def compare(cpu: dict[str, float | None], cuda: dict[str, float | None], tolerances=TOLERANCES) -> list[Row]:
    """One row per figure: ok when |cuda - cpu| <= tolerance; a figure missing on either side is a FAIL."""
    rows = []
    for key, (tol, why) in tolerances.items():
        a, b = cpu.get(key), cuda.get(key)
        if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
            rows.append(Row(f"tiny {key}", _num(a), _num(b), f"±{tol:g} ({why})", "FAIL"))
            continue
        ok = abs(b - a) <= tol + 1e-9
        rows.append(Row(f"tiny {key}", _num(a), _num(b), f"±{tol:g} ({why})", "ok" if ok else "MISMATCH"))
    return rows


def format_table(rows: list[Row], title: str = "GPU check") -> str:
    head = ["| check | CPU | CUDA | tolerance | result |", "|---|---|---|---|---|"]
    body = [f"| {r.check} | {r.cpu} | {r.cuda} | {r.tolerance} | {r.result} |" for r in rows]
    bad = sum(r.bad for r in rows)
    verdict = "all rows ok" if not bad else f"{bad} row(s) MISMATCH/FAIL"
    return "\n".join([f"## {title}: {verdict}", ""] + head + body) + "\n"


def sh(cmd: list[str], timeout: float, log: Path, env: dict | None = None) -> tuple[int, float]:
    """Run cmd with its output appended to log; (exit status, seconds); 124 on timeout."""
    t0 = time.time()
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        try:
            rc = subprocess.run(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, timeout=timeout,
                                env={**os.environ, **(env or {})}).returncode
        except subprocess.TimeoutExpired:
            rc = 124
    return rc, time.time() - t0


def tiny_args(work: Path, runs: str, device: str) -> list[str]:
    return ["--config", str(REPO / "configs" / "tiny.yaml"), "--set", f"run.runs_dir={work / runs}",
            "--set", f"dataset.root={work / 'data'}", "--set", f"run.device={device}", "--set", "run.progress=false"]


def step_tests(log: Path) -> list[Row]:
    rc, s = sh([PY, "-m", "pytest", "-q", "-rs", "-k", "cuda", "tests/"], 120, log)   # -k is case-insensitive
    text = log.read_text()
    tail = text[text.rfind("\n$ "):]
    skipped_cuda = any(l.startswith("SKIPPED") and "cuda" in l.lower() for l in tail.splitlines())
    ok = rc == 0 and not skipped_cuda
    return [Row("CUDA-marked tests (pytest -k cuda)", "–", f"rc {rc}, {s:.0f} s" + (", CUDA test skipped" if skipped_cuda
                                                                                    else ""), "pass, none skipped",
                "ok" if ok else "FAIL")]


def step_tiny(work: Path, log: Path) -> tuple[list[Row], dict]:
    cli = [PY, "-m", "neurocs.run.cli"]
    prep = ("import sys; from neurocs.run.config import load_config; from neurocs.run.pipeline import prepare_data; "
            "prepare_data(load_config(sys.argv[1], sys.argv[2:]), progress=False)")
    sh([PY, "-c", prep, str(REPO / "configs" / "tiny.yaml"), f"dataset.root={work / 'data'}"], 120, log)
    procs = {}                                      # the shared world exists: both runs at once (CPU needs no GPU)
    for dev in ("cpu", "cuda"):
        f = open(work / f"tiny_{dev}.log", "w")
        procs[dev] = (subprocess.Popen(cli + tiny_args(work, f"runs_{dev}", dev) + ["run", "--stages", "all"], cwd=REPO,
                                       stdout=f, stderr=subprocess.STDOUT), f, time.time())
    rows, out = [], {}
    for dev, (p, f, t0) in procs.items():
        try:
            rc = p.wait(timeout=300)
        except subprocess.TimeoutExpired:
            p.kill()
            rc = 124
        f.close()
        out[dev] = {"rc": rc, "seconds": round(time.time() - t0, 1)}
        with open(log, "a") as lf:
            lf.write((work / f"tiny_{dev}.log").read_text())
    sums = {}
    for dev in ("cpu", "cuda"):
        p = work / f"runs_{dev}" / "tiny" / "summary.json"
        sums[dev] = json.loads(p.read_text()) if p.exists() else {}
    rows.append(Row("tiny pipeline run --stages all", f"rc {out['cpu']['rc']}, {out['cpu']['seconds']} s",
                    f"rc {out['cuda']['rc']}, {out['cuda']['seconds']} s", "both exit 0",
                    "ok" if out["cpu"]["rc"] == 0 and out["cuda"]["rc"] == 0 else "FAIL"))
    dev_cuda = ((sums["cuda"].get("stages") or {}).get("stage3_student") or {}).get("manifest", {}).get("device")
    rows.append(Row("tiny run's recorded device", "cpu", str(dev_cuda), "cuda", "ok" if dev_cuda == "cuda" else "FAIL"))
    rows += compare(figures(sums["cpu"]), figures(sums["cuda"]))
    return rows, {"runs": out, "cpu": figures(sums["cpu"]), "cuda": figures(sums["cuda"])}


PNP_CODE = r"""
import json, sys, time, numpy as np, torch
sys.path.insert(0, "tests")                  # the PnP test fixtures (run with cwd = the repository)
from neurocs.geometry.pnp import solve_pnp_4dof
from pnp_fixtures import synthetic_problem
out = {}
for N in (1024, 8192):
    pr = synthetic_problem(N, 1024, seed=0, noise_px=1.0, outlier_frac=0.1)
    res = {}
    for name, dev, backend in (("cpu_numba", "cpu", "numba"), ("cuda_torch", "cuda", "torch")):
        x, p = (torch.as_tensor(a, dtype=torch.float64).to(dev) for a in (pr.x_obj, pr.p_norm))
        w, b = torch.ones(x.shape[:2], dtype=torch.float64, device=dev), torch.as_tensor(pr.b).to(dev)
        solve_pnp_4dof(x[:64], p[:64], w[:64], b, generator=torch.Generator().manual_seed(0), backend=backend)
        if dev == "cuda": torch.cuda.synchronize()
        t0 = time.perf_counter()
        r = solve_pnp_4dof(x, p, w, b, generator=torch.Generator().manual_seed(0), backend=backend)
        if dev == "cuda": torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        yaw, t = r.yaw.double().cpu().numpy(), r.t.double().cpu().numpy()
        dyaw = np.abs((yaw - pr.yaw + np.pi) % (2 * np.pi) - np.pi)
        res[name] = {"objects_per_s": N / dt, "yaw_err_median": float(np.median(dyaw)),
                     "t_err_median": float(np.median(np.linalg.norm(t - pr.t, axis=-1))), "yaw": yaw.tolist()}
    a, b = np.array(res["cpu_numba"].pop("yaw")), np.array(res["cuda_torch"].pop("yaw"))
    res["yaw_agree_median"] = float(np.median(np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)))
    out[N] = res
print("PNP_JSON " + json.dumps(out))
"""


def step_pnp(log: Path) -> tuple[list[Row], dict]:
    p = subprocess.run([PY, "-c", PNP_CODE], cwd=REPO, capture_output=True, text=True, timeout=180)
    with open(log, "a") as f:
        f.write("\n$ pnp bench\n" + p.stdout + p.stderr)
    line = next((l for l in p.stdout.splitlines() if l.startswith("PNP_JSON ")), None)
    if p.returncode != 0 or line is None:
        return [Row("PnP bench (K = 1,024)", "–", f"rc {p.returncode}", "runs", "FAIL")], {}
    res = json.loads(line[len("PNP_JSON "):])
    rows = []
    for N, r in res.items():
        c, g = r["cpu_numba"], r["cuda_torch"]
        good = (g["yaw_err_median"] <= 1.5 * c["yaw_err_median"] + 1e-3 and
                g["t_err_median"] <= 1.5 * c["t_err_median"] + 0.01 and r["yaw_agree_median"] < 0.005)
        rows.append(Row(f"PnP N = {int(N):,}: objects/s (median yaw err rad / t err m)",
                        f"{c['objects_per_s']:,.0f} ({c['yaw_err_median']:.4f} / {c['t_err_median']:.3f})",
                        f"{g['objects_per_s']:,.0f} ({g['yaw_err_median']:.4f} / {g['t_err_median']:.3f})",
                        "CUDA errors <= 1.5 x numba's (+1e-3 rad / +1 cm); yaws agree to 0.005 rad (median)",
                        "ok" if good else "MISMATCH"))
    return rows, res


DDP_CODE = r"""
import os, torch, torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
local = int(os.environ["LOCAL_RANK"]); torch.cuda.set_device(local)
dist.init_process_group("nccl")
m = DDP(torch.nn.Linear(8, 1).cuda(), device_ids=[local])
m(torch.ones(4, 8, device="cuda") * (dist.get_rank() + 1)).sum().backward()
x = torch.ones(1, device="cuda"); dist.all_reduce(x)
assert int(x.item()) == dist.get_world_size(), x
g = m.module.weight.grad.clone(); dist.all_reduce(g); g /= dist.get_world_size()
assert torch.allclose(g, m.module.weight.grad), "DDP gradient is not the average over ranks"
print(f"NCCL_OK rank {dist.get_rank()} of {dist.get_world_size()} backend {dist.get_backend()}")
dist.destroy_process_group()
"""


def step_ddp(work: Path, log: Path, ngpu: int) -> list[Row]:
    rows = []
    script = work / "nccl_smoke.py"
    script.write_text(DDP_CODE)
    run = [PY, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ngpu}"]
    rc, s = sh(run + [str(script)], 120, log)
    nccl_ok = log.read_text().count("NCCL_OK") >= ngpu
    rows.append(Row(f"NCCL all-reduce + DDP gradient, {ngpu} GPU(s)", "–", f"rc {rc}, {s:.0f} s", "exit 0, every rank",
                    "ok" if rc == 0 and nccl_ok else "FAIL"))
    rc, s = sh(run + ["-m", "neurocs.run.distributed"] + tiny_args(work, "runs_cuda", "cuda") +
               ["run", "--stages", "3", "--force"], 300, log)
    rows.append(Row(f"stage 3 under torchrun, NCCL, {ngpu} process(es)", "–", f"rc {rc}, {s:.0f} s", "exit 0",
                    "ok" if rc == 0 else "FAIL"))
    return rows


def step_throughput(work: Path, log: Path) -> tuple[list[Row], dict]:
    args = ["--config", str(REPO / "pipeline.yaml"), "--set", f"run.runs_dir={work / 'runs_speed'}",
            "--set", f"dataset.root={work / 'data_speed'}", "--set", "run.device=cuda", "--set", "run.progress=false",
            "--set", "synth.frames=40", "--set", "stage1.steps=150", "--set", "stage1.checkpoint_every=1000",
            "--set", "stage3.epochs=3", "--set", "stage3.val_every=1000"]
    rc, s = sh([PY, "-m", "neurocs.run.cli"] + args + ["run", "--stages", "1-3"], 420, log)
    root = work / "runs_speed" / "synthetic"
    rays = crops = None
    for m in root.glob("stage1_shape/*/manifest.json"):
        rays = json.loads(m.read_text()).get("metrics", {}).get("train_rays_per_s")
    for m in root.glob("stage3_student/*/metrics.jsonl"):
        recs = [json.loads(l) for l in m.read_text().splitlines() if l.strip()]
        crops = recs[-1].get("crops_per_s") if recs else None
    rows = [Row("stage-1 training rays/s (default config, 40-frame world, 150 steps)", "12.0 k (README, 2-core CPU)",
                _num(rays), "info", "info" if rays else "FAIL"),
            Row("stage-3 training crops/s (ResNet-18 64², batch 32, last of 3 epochs)", "58.7 (README, 2-core CPU)",
                _num(crops), "info", "info" if crops else "FAIL")]
    if rc != 0:
        rows.append(Row("throughput run (stages 1-3 on cuda)", "–", f"rc {rc}, {s:.0f} s", "exit 0", "FAIL"))
    return rows, {"rays_per_s": rays, "crops_per_s": crops}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "gpu_check", help="writes <out>.md, .json, .log")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default <out>_work)")
    ap.add_argument("--only", default="tests,tiny,pnp,ddp,speed", help="comma-separated steps")
    a = ap.parse_args(argv)
    import torch
    if not torch.cuda.is_available():
        print("gpu-check: torch.cuda.is_available() is False in this environment (CPU torch?)", file=sys.stderr)
        return 1
    ngpu = torch.cuda.device_count()
    out = a.out
    out.parent.mkdir(parents=True, exist_ok=True)
    work = a.work or out.with_name(out.name + "_work")
    work.mkdir(parents=True, exist_ok=True)
    log = out.with_suffix(".log")
    log.write_text("")
    steps = set(a.only.split(","))
    rows, figs, t0 = [], {"gpu": torch.cuda.get_device_name(0), "gpus": ngpu, "torch": torch.__version__}, time.time()
    rows.append(Row("device", "–", f"{ngpu} x {figs['gpu']}, torch {torch.__version__}", "info", "info"))
    if "tests" in steps:
        rows += step_tests(log)
    if "tiny" in steps:
        r, figs["tiny"] = step_tiny(work, log)
        rows += r
    if "pnp" in steps:
        r, figs["pnp"] = step_pnp(log)
        rows += r
    if "ddp" in steps:
        rows += step_ddp(work, log, ngpu)
    if "speed" in steps:
        r, figs["speed"] = step_throughput(work, log)
        rows += r
    table = format_table(rows, f"GPU check ({time.time() - t0:.0f} s)")
    print(table)
    out.with_suffix(".md").write_text(table)
    figs["rows"] = [r.__dict__ for r in rows]
    out.with_suffix(".json").write_text(json.dumps(figs, indent=1, default=str))
    print(f"table: {out.with_suffix('.md')}; log: {log}")
    return 1 if any(r.bad for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
