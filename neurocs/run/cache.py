"""The artifact store (docs/DESIGN.md §4).

    runs/<run-name>/<stage>/<key>/      a published artifact: its files, config.yaml, manifest.json (last)
    runs/<run-name>/<stage>/.<key>.partial/   work in progress (checkpoints live here; survives a kill)

An artifact is complete if and only if its ``manifest.json`` exists. Publishing renames the partial
folder to ``<key>`` and only then writes the manifest, so a killed run never leaves a folder that a
later run would trust; a ``<key>`` folder without manifest is discarded on the next run.

The manifest records every file of the artifact with its size and SHA-256 (``files``): ``status`` and a
skipped stage check the sizes (:meth:`ArtifactRef.check_files`, cheap), a stage that reads the artifact
checks the checksums (``checksums=True``), so a damaged file is named, never used. An artifact whose
manifest has no ``files`` (made before they were recorded) is *unverified*: it is made again.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neurocs import __version__
from neurocs.utils.atomic import atomic_write_text
from neurocs.utils.errors import DamagedFileError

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
            m = json.loads(self.manifest_path.read_text())
        except (OSError, ValueError) as e:
            raise DamagedFileError(f"{self.manifest_path}: unreadable manifest ({e}); the artifact is damaged") from None
        if not isinstance(m, dict):
            raise DamagedFileError(f"{self.manifest_path}: not a manifest (a JSON object); the artifact is damaged")
        return m

    def is_verified(self) -> bool:
        """Complete, and its manifest records its files (sizes and checksums)."""
        try:
            return self.is_complete() and isinstance(self.manifest().get("files"), dict)
        except DamagedFileError:
            return True             # verified in the sense of "not an older artifact": check_files names it

    def check_files(self, checksums: bool = False) -> str | None:
        """None when every file the manifest records is there with its size (and, with ``checksums``, its
        SHA-256); else one line naming the first damaged file (or the manifest). Call on a complete,
        verified artifact."""
        try:
            files = self.manifest().get("files")
        except DamagedFileError as e:
            return str(e)
        if not isinstance(files, dict):
            return f"{self.manifest_path}: records no files (made before artifacts recorded their files)"
        for rel, rec in sorted(files.items()):
            f = self.path / rel
            try:
                size = f.stat().st_size
            except OSError:
                return f"{f}: missing (the manifest records {rec.get('size')} bytes)"
            if size != rec.get("size"):
                return f"{f}: {size} bytes, the manifest records {rec.get('size')}: truncated or altered"
        if checksums:
            for rel, rec in sorted(files.items()):
                f = self.path / rel
                try:
                    digest = sha256_file(f)
                except OSError as e:
                    return f"{f}: cannot be read ({e.strerror or e})"
                if digest != rec.get("sha256"):
                    return f"{f}: its SHA-256 differs from the manifest's: altered or damaged"
        return None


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
        """Record every file (size, SHA-256), rename the partial folder to the key and write manifest.json
        last. If the manifest cannot be written (a full disk), the folder goes back to its partial name, so
        nothing half-published is left and the next run resumes from there."""
        atomic_write_text(ref.partial / "config.yaml", config_yaml)
        files = file_records(ref.partial)
        if ref.path.exists():
            trash = ref.path.parent / f".{ref.key}.old{os.getpid()}"
            os.replace(ref.path, trash)
            shutil.rmtree(trash, ignore_errors=True)
        os.replace(ref.partial, ref.path)
        manifest = dict(manifest)
        manifest.setdefault("package_version", __version__)
        manifest.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        manifest["size_bytes"] = sum(r["size"] for r in files.values())
        manifest["files"] = files
        try:
            atomic_write_text(ref.manifest_path, json.dumps(manifest, indent=2, sort_keys=True, default=str))
        except BaseException:
            try:
                os.replace(ref.path, ref.partial)
            except OSError:
                pass                # a <key> folder without manifest is discarded by the next run
            raise


def sha256_file(path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                return h.hexdigest()
            h.update(b)


def file_records(root: Path) -> dict[str, dict]:
    """{relative path: {"size", "sha256"}} of every file under ``root`` but the manifest (sorted)."""
    root = Path(root)
    out = {}
    for f in sorted(root.rglob("*")):
        if f.is_file() and not f.is_symlink():
            rel = f.relative_to(root).as_posix()
            if rel != MANIFEST:
                out[rel] = {"size": f.stat().st_size, "sha256": sha256_file(f)}
    return out


def verify_artifact_file(path) -> None:
    """If ``path`` lies in a published artifact (a ``manifest.json`` in one of its folders) that records
    it, raise :class:`DamagedFileError` when its size or SHA-256 differ (a command reading one file of an
    artifact, e.g. ``inspect``)."""
    p = Path(path).resolve()
    for d in p.parents:
        m = d / MANIFEST
        if m.is_file():
            try:
                rec = (json.loads(m.read_text()).get("files") or {}).get(p.relative_to(d).as_posix())
            except (OSError, ValueError, AttributeError):
                return
            if rec is None:
                return
            if p.stat().st_size != rec.get("size") or sha256_file(p) != rec.get("sha256"):
                num = "".join(c for c in d.parent.name.split("_")[0] if c.isdigit()) or "N"
                raise DamagedFileError(f"{path}: its size or SHA-256 differs from {m}: the file is damaged; make "
                                       f"the artifact again (neurocs-pipeline run --stages {num} --force)")
            return


def folder_size(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
