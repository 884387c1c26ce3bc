"""The artifact store (docs/DESIGN.md §4).

    runs/<run-name>/<stage>/<key>/      a published artifact: its files, config.yaml, manifest.json (last)
    runs/<run-name>/<stage>/.<key>.partial/   work in progress (checkpoints live here; survives a kill)

An artifact is complete if and only if its ``manifest.json`` exists. Publishing renames the partial
folder to ``<key>`` and only then writes the manifest, so a killed run never leaves a folder that a
later run would trust; a ``<key>`` folder without manifest is discarded on the next run.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neurocs import __version__
from neurocs.atomic import atomic_write_text

MANIFEST = "manifest.json"


@dataclass(frozen=True)
class ArtifactRef:
    stage: str
    key: str
    path: Path           # runs/<name>/<stage>/<key>

    @property
    def partial(self) -> Path:
        return self.path.parent / f".{self.key}.partial"

    @property
    def manifest_path(self) -> Path:
        return self.path / MANIFEST

    def is_complete(self) -> bool:
        return self.manifest_path.is_file()

    def manifest(self) -> dict:
        try:
            return json.loads(self.manifest_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise RuntimeError(f"{self.manifest_path}: unreadable manifest ({e})") from None


class ArtifactStore:
    """Artifacts of one run: ``<runs_dir>/<run_name>/<stage>/<key>/``."""

    def __init__(self, runs_dir: str | Path, run_name: str):
        self.root = Path(runs_dir) / run_name

    def ref(self, stage: str, key: str) -> ArtifactRef:
        return ArtifactRef(stage, key, self.root / stage / key)

    def other_versions(self, stage: str, key: str) -> list[ArtifactRef]:
        """Complete artifacts of the stage under other keys (what makes a stage 'stale')."""
        d = self.root / stage
        if not d.is_dir():
            return []
        refs = [self.ref(stage, p.name) for p in d.iterdir() if p.is_dir() and not p.name.startswith(".") and p.name != key]
        return sorted([r for r in refs if r.is_complete()], key=lambda r: r.manifest_path.stat().st_mtime)

    def begin(self, ref: ArtifactRef, force: bool = False) -> Path:
        """Prepare the partial folder (kept across kills for resuming unless force)."""
        if ref.path.exists() and not ref.is_complete():
            shutil.rmtree(ref.path)  # renamed but never finished: not trusted
        if force and ref.partial.exists():
            shutil.rmtree(ref.partial)
        ref.partial.mkdir(parents=True, exist_ok=True)
        return ref.partial

    def publish(self, ref: ArtifactRef, manifest: dict[str, Any], config_yaml: str) -> None:
        """Rename the partial folder to the key and write manifest.json last."""
        atomic_write_text(ref.partial / "config.yaml", config_yaml)
        if ref.path.exists():
            trash = ref.path.parent / f".{ref.key}.old{os.getpid()}"
            os.replace(ref.path, trash)
            shutil.rmtree(trash, ignore_errors=True)
        os.replace(ref.partial, ref.path)
        manifest = dict(manifest)
        manifest.setdefault("package_version", __version__)
        manifest.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        manifest["size_bytes"] = folder_size(ref.path)
        atomic_write_text(ref.manifest_path, json.dumps(manifest, indent=2, sort_keys=True, default=str))


def folder_size(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
