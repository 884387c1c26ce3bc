"""``runs/<name>/report.md`` and ``runs/<name>/summary.json``: a whole pipeline run, read back from its artifacts.

The report is a document a researcher reads: a headline, then per stage a small table of the figures
that matter (units, one line of meaning) and its pictures, the run's environment (CPU, a measured float32
matmul rate, library versions, device), the config's differences from the defaults, and each stage's
time / peak memory / artifact size. ``summary.json`` holds the full metric set for scripts (every
manifest, the stages' own entries such as eval.json, quality.json, analysis.json, the environment, the
config).

Each stage writes its own section (``StageSpec.report``, :mod:`neurocs.reports.reporting`): the frame here names no
stage. The sections are built in stage order, each seeing the figures of those before it; the one that
holds the run's result (``ReportSection.lead``) comes first, under the headline it gives. Everything is
read from published artifacts (manifest.json and the files the sections read) -- never a stage's run
code -- and the pictures are copied into ``report_assets/``. Every section is optional: a missing file or
key leaves its lines out.
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from neurocs.utils.atomic import atomic_write_text
from neurocs.run.config import PipelineConfig, to_plain
from neurocs.utils.hw import cpu_model
from neurocs.reports.reporting import Assets, ReportSection, SectionInput, StageData, fmt, read_json
from neurocs.run.stage import StageSpec

__all__ = ["write_report", "config_differences", "environment", "matmul_gflops"]


# ---------------------------------------------------------------------------------------------- reading

def _without_file_list(manifest: dict) -> dict:
    """A manifest for summary.json: its per-file records (thousands for stage 4's result files) replaced by
    their count."""
    m = dict(manifest or {})
    if isinstance(m.get("files"), dict):
        m["files"] = len(m["files"])
    return m


def _discover() -> dict[str, StageSpec]:
    try:
        from neurocs.run.pipeline import discover_stages
        return discover_stages()
    except Exception:  # noqa: BLE001 -- the report never fails for a stage it cannot load
        return {}


def _stage_data(cfg: PipelineConfig, records, stages: dict[str, StageSpec]) -> dict[str, StageData]:
    """The run's records, completed by the published artifacts of the config's other stages, in stage order."""
    out: dict[str, StageData] = {}
    for r in records or []:
        path = Path(r.path) if r.path else None
        m = read_json(path / "manifest.json") if path else None
        if m is None and getattr(r, "metrics", None):
            m = {"metrics": r.metrics, "seconds": getattr(r, "seconds", 0.0)}
        out[r.name] = StageData(r.name, r.key, bool(r.ran), path, m or {})
    try:
        from neurocs.run.pipeline import pipeline_status
        statuses = pipeline_status(cfg, stages) if stages else []
    except Exception:  # noqa: BLE001 -- the report never fails for a stage it cannot resolve
        statuses = []
    root = Path(cfg.run.runs_dir) / cfg.run.name
    for s in statuses:
        if s.name in out or s.state != "fresh":
            continue
        path = root / s.name / s.key
        out[s.name] = StageData(s.name, s.key, False, path, read_json(path / "manifest.json") or {})
    order = list(stages)
    return dict(sorted(out.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))


def _sections(cfg: PipelineConfig, data: dict[str, StageData], stages: dict[str, StageSpec], root: Path,
              assets: Assets) -> dict[str, ReportSection]:
    """Each published stage's own section, in stage order; each sees the figures of those before it."""
    out: dict[str, ReportSection] = {}
    figures: dict = {}
    for name, st in data.items():
        spec = stages.get(name)
        if spec is None or spec.report is None:
            continue
        sec = spec.report(SectionInput(cfg, st, f"Stage {spec.number}: {spec.title}", root, assets, dict(figures)))
        figures.update(sec.figures)
        out[name] = sec
    return out


# ---------------------------------------------------------------------------------------------- environment

def matmul_gflops(seconds: float = 1.0, n: int = 1024) -> float:
    """float32 matmul rate of this process (torch, its current thread count): n x n products for about
    ``seconds`` after one warm-up; 2 n^3 FLOP each."""
    import torch
    a = torch.randn(n, n, dtype=torch.float32)
    b = torch.randn(n, n, dtype=torch.float32)
    torch.mm(a, b)
    reps, t0 = 0, time.perf_counter()
    while True:
        torch.mm(a, b)
        reps += 1
        el = time.perf_counter() - t0
        if el >= seconds:
            return 2.0 * n ** 3 * reps / el / 1e9


def _version(*dists: str) -> str | None:
    for d in dists:
        try:
            return metadata.version(d)
        except metadata.PackageNotFoundError:
            continue
    return None


def environment(devices=(), measure: bool = True) -> dict:
    """CPU model, cores, torch threads, a measured float32 matmul rate (~1 s), library versions, device(s)."""
    import torch
    env = {"cpu_model": cpu_model(), "logical_cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
           "python": platform.python_version(), "platform": platform.platform(),
           "torch": torch.__version__, "numba": _version("numba"), "open3d": _version("open3d-cpu", "open3d"),
           "numpy": np.__version__, "tensorboard": _version("tensorboard"),
           "devices": sorted({str(d) for d in devices if d}),
           "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
    if measure:
        env["matmul_fp32_gflops"] = round(matmul_gflops(1.0), 1)
        env["matmul_note"] = (f"measured when the report was written: 1024x1024 float32 torch.mm, "
                              f"{env['torch_threads']} thread(s), ~1 s")
    return env


# ---------------------------------------------------------------------------------------------- config

def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def config_differences(cfg: PipelineConfig) -> list[tuple[str, Any, Any]]:
    """(key, default, this run's value) for every field that differs from the defaults (the dataclass
    defaults, relative paths resolved against the current folder as ``load_config(None)`` does)."""
    from neurocs.run.config import load_config
    try:
        defaults = load_config(None)
    except Exception:  # noqa: BLE001
        defaults = PipelineConfig()
    mine, default = _flat(to_plain(cfg)), _flat(to_plain(defaults))
    return [(k, default.get(k), v) for k, v in mine.items() if default.get(k) != v]


# ---------------------------------------------------------------------------------------------- writing

def write_report(cfg: PipelineConfig, records=None, measure_environment: bool = True,
                 stages: dict[str, StageSpec] | None = None) -> Path:
    """Write ``<runs_dir>/<name>/report.md`` (+ ``report_assets/``) and ``summary.json`` from the run's
    records (``neurocs.run.pipeline.StageRunRecord``; stages missing from them are taken from the config's
    published artifacts). ``stages``: the registered stages (default: discovered). Returns the report's path."""
    root = Path(cfg.run.runs_dir) / cfg.run.name
    root.mkdir(parents=True, exist_ok=True)
    folder = root / "report_assets"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    assets = Assets(folder)
    stages = stages if stages is not None else _discover()
    data = _stage_data(cfg, records, stages)
    env = environment([st.manifest.get("device") for st in data.values()], measure=measure_environment)
    sections = _sections(cfg, data, stages, root, assets)

    lines = [f"# neurocs run `{cfg.run.name}`", "",
             f"Written {time.strftime('%Y-%m-%d %H:%M:%S')} from the artifacts in `{root}`; dataset: "
             f"{cfg.dataset.kind} (`{cfg.dataset.root}`). Every figure below is also in "
             f"[`summary.json`](summary.json).", ""]
    head = next((sec for sec in sections.values() if sec.headline), None)
    if head is not None:
        lines += ["## Headline", ""] + head.headline
    lines += [x for lead in (True, False) for sec in sections.values() if sec.lead == lead for x in sec.lines]

    # environment, config, stages
    lines += ["## Environment", "", "| item | value |", "|---|---|",
              f"| CPU | {env['cpu_model']} ({env['logical_cores']} logical cores, torch uses {env['torch_threads']}) |"]
    if "matmul_fp32_gflops" in env:
        lines.append(f"| float32 matmul | {env['matmul_fp32_gflops']:.1f} GFLOP/s ({env['matmul_note']}) |")
    lines += [f"| device | {', '.join(env['devices']) or '–'}" + (f" ({env['cuda']})" if env["cuda"] else "") + " |",
              f"| torch / numba / open3d | {env['torch']} / {env['numba'] or '–'} / {env['open3d'] or '–'} |",
              f"| python, numpy | {env['python']}, {env['numpy']} |", ""]
    diffs = config_differences(cfg)
    lines += ["## Configuration: differences from the defaults", ""]
    if diffs:
        lines += ["| key | default | this run |", "|---|---|---|"]
        lines += [f"| `{k}` | `{d}` | `{v}` |" for k, d, v in diffs] + [""]
    else:
        lines += ["None: this run uses the defaults.", ""]
    lines += ["## Stages: time, memory, size", "",
              "Wall time of the stage, peak resident memory of its process so far (the stages of one `run` share "
              "a process), size of the published artifact.", "",
              "| stage | key | this run | wall s | peak RSS GB | artifact MB | device |", "|---|---|---|---|---|---|---|"]
    for st in data.values():
        mf = st.manifest
        lines.append(f"| {st.name} | [`{st.key}`]({_rel(root, st.path)}) | {'ran' if st.ran else 'cached'} | "
                     f"{fmt(mf.get('seconds'), 1)} | {fmt(_div(mf.get('peak_rss_bytes'), 1e9), 2)} | "
                     f"{fmt(_div(mf.get('size_bytes'), 1e6), 1)} | {mf.get('device', '–')} |")
    lines.append("")

    summary = {"run": cfg.run.name, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
               "headline": head.headline_figures if head is not None else {},
               **{k: v for sec in sections.values() for k, v in sec.summary.items()},
               "stages": {n: {"key": st.key, "ran": st.ran, "path": str(st.path) if st.path else None,
                              "manifest": _without_file_list(st.manifest)} for n, st in data.items()},
               "environment": env, "config_differences": [{"key": k, "default": d, "value": v} for k, d, v in diffs],
               "config": to_plain(cfg), "pictures": assets.items}
    atomic_write_text(root / "summary.json", json.dumps(summary, indent=1, default=str) + "\n")
    out = root / "report.md"
    atomic_write_text(out, "\n".join(lines) + "\n")
    return out


def _div(a, b):
    return a / b if isinstance(a, (int, float)) else None


def _rel(root: Path, p: Path | None) -> str:
    if p is None:
        return ""
    try:
        return str(p.relative_to(root))
    except ValueError:
        return str(p)
