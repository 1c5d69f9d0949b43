"""Committed results of experiment runs: the evaluation outputs of each (row, seed) in a folder of the
repository, so that a fresh clone holds them (issue 23).

`RESULTS/<run key>/seed-<s>/` mirrors `OUT/runs/<run key>/seed-<s>/` (the key is the training command
without its seed, `vlp.experiments.experiment.run_dir_for`; a reference planner's key names it), so a run
two experiments share is committed once. A folder holds the run's result files (`RESULT_PATTERNS`:
config.json, experiment-times.json, every eval-*.json with its eval-*.samples.parquet, each drive-*/
folder's drive.json and drive.routes.parquet; never checkpoints or model weights) and `manifest.json`
(kind `results`: the run, what identifies it, and the sha256 and size of every file), written last.

A commit is atomic: the files are copied into `seed-<s>.tmp-<pid>/`, its manifest written last, and the
folder swapped in by renames; a killed commit leaves the former folder (or none) and a `.tmp-` folder git
ignores. Reading verifies every listed file against the manifest: one that fails is a one-line VLPError
naming the file. A folder without a manifest is not committed.
"""
from __future__ import annotations

import contextlib
import fnmatch
import os
import shutil
from pathlib import Path

from vlp.core.errors import VLPError
from vlp.core.fileio import sha256_file, verify_sha256_once
from vlp.core.manifest import read_manifest, write_manifest
from vlp.experiments.launch import SOURCE_ROOT

RESULTS_FORMAT = 1
DEFAULT_RESULTS = SOURCE_ROOT / "docs" / "results" / "runs"  # in the repository: a fresh clone holds it
MANIFEST = "manifest.json"
# a run folder's result files (relative paths, fnmatch); checkpoints/, model.pt, logs and plots stay out
RESULT_PATTERNS = ("config.json", "embeddings.json", "experiment-times.json", "eval-*.json", "eval-*.samples.parquet",
                   "drive-*/drive.json", "drive-*/drive.routes.parquet")


def result_files(run_dir: Path) -> list[str]:
    """The result files of a run folder, as sorted paths relative to it."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    out = []
    for p in run_dir.rglob("*"):
        rel = p.relative_to(run_dir).as_posix()
        if p.is_file() and ".tmp-" not in rel and any(fnmatch.fnmatchcase(rel, pat) for pat in RESULT_PATTERNS):
            if rel.count("/") <= 1:
                out.append(rel)
    return sorted(out)


def _fix(folder: Path) -> str:
    return (f"restore it with `git checkout -- {folder}` or delete {folder} (its run is then redone by "
            "`cli.py experiment`)")


def read_committed(folder: Path) -> dict | None:
    """The manifest of a committed results folder with every listed file verified, or None when the
    folder holds no manifest (not committed). A listed file that is missing or fails its sha256 is a
    one-line VLPError naming it."""
    folder = Path(folder)
    m = read_manifest(folder / MANIFEST, "results", RESULTS_FORMAT, _fix(folder), required=False)
    if m is None:
        return None
    files = m.get("files")
    if not isinstance(files, dict):
        raise VLPError(f"{folder / MANIFEST}: field 'files' is not an object; {_fix(folder)}")
    for rel, entry in files.items():
        if not isinstance(entry, dict) or rel.startswith("/") or ".." in Path(rel).parts:
            raise VLPError(f"{folder / MANIFEST}: entry {rel!r} is not a file of the folder; {_fix(folder)}")
        verify_sha256_once(folder / rel, entry.get("sha256"), _fix(folder), "committed result file")
    return m


def commit(run_dir: Path, folder: Path, identity: dict) -> dict:
    """Copy `run_dir`'s result files into the results folder `folder` atomically, manifest last.

    Files committed before and absent from `run_dir` are kept when they belong to the same training
    (the same config.json, or no config.json in either); otherwise the folder holds `run_dir`'s alone.
    `identity`: what names the run (its run key, seed, training arguments). -> the manifest written."""
    run_dir, folder = Path(run_dir), Path(folder)
    fresh = result_files(run_dir)
    if not fresh:
        raise VLPError(f"{run_dir}: no result files to commit (expected {', '.join(RESULT_PATTERNS)})")
    old = read_committed(folder) if (folder / MANIFEST).exists() else None
    sources = {rel: run_dir / rel for rel in fresh}
    if old is not None and _same_training(run_dir, folder, old):
        for rel in old["files"]:
            sources.setdefault(rel, folder / rel)
    stage = folder.with_name(f"{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(stage, ignore_errors=True)
    try:
        files = {}
        for rel, src in sorted(sources.items()):
            dst = stage / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
            files[rel] = {"sha256": sha256_file(dst), "bytes": dst.stat().st_size}
        man = write_manifest(stage / MANIFEST, {"format": RESULTS_FORMAT, **identity, "files": files}, "results")
        _swap(stage, folder)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return man


def _same_training(run_dir: Path, folder: Path, old: dict) -> bool:
    a, b = run_dir / "config.json", folder / "config.json"
    if "config.json" not in old["files"]:
        return not a.exists()
    return a.exists() and sha256_file(a) == old["files"]["config.json"]["sha256"]


def _swap(stage: Path, folder: Path) -> None:
    """Replace `folder` by `stage` with renames (the parent is created when missing)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    if not folder.exists():
        os.replace(stage, folder)
        return
    gone = folder.with_name(f"{folder.name}.tmp-old-{os.getpid()}")
    shutil.rmtree(gone, ignore_errors=True)
    os.replace(folder, gone)
    try:
        os.replace(stage, folder)
    except BaseException:
        os.replace(gone, folder)
        raise
    with contextlib.suppress(OSError):
        shutil.rmtree(gone)


def has(manifest: dict | None, rel: str) -> bool:
    """Whether a committed manifest lists `rel`."""
    return manifest is not None and rel in manifest.get("files", {})
