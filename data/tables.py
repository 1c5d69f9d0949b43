"""Derived per-sample tables from a nuScenes-format dataroot: samples, agents, lanes, cameras.

`ensure_tables(dataroot, version, work)` builds `WORK/tables/*.parquet` when they are missing
or stale and is a no-op otherwise; `WORK/tables/manifest.json` is written last and is the
commit marker. Staleness is a content fingerprint: sha256 of every input file (the 13 JSON
tables, vlp_splits.json, the map expansion files, the official split lists when used) plus
the build config and `FORMAT_VERSION` (bump it by hand when the tables' meaning changes).
No file times go into the key.

Frames and rules (docs/contracts.md):
- Geometry is in the sample's current ego frame: the ego pose of its LIDAR_TOP keyframe
  (x forward, y left, z up, metres).
- Ego future: the ego poses of the next 6 keyframes via `sample.next`; mask 0 past the scene end.
- Command: VAD's rule on the last valid future point (y >= 2 left, y <= -2 right, else
  straight; no valid point -> straight); command_id in VAD's order (0 right, 1 left, 2 straight).
- Ego motion, past only (data/ego_status.py has the exact rules): `ego_status` (vx, vy, ax, ay,
  yaw_rate, speed), `can_bus` (speed, ax, ay, yaw_rate, dx, dy, dyaw, vx, vy), `ego_status_valid`,
  `ego_hist_traj`/`ego_hist_mask` (previous 4 keyframes in the current ego frame) from the
  keyframe's ego pose and earlier ones of its scene: previous keyframes and LIDAR_TOP sweeps
  (velocity from the latest pose >= `status_min_gap` back and at most `max_time_diff` back;
  values 0 and `ego_status_valid` false where none exists).
- LIDAR_TOP: `lidar_filename` (relative to the dataroot) and `lidar2ego` (row-major 4x4, the
  LIDAR_TOP calibrated sensor: lidar frame -> the current ego frame, which is the ego pose at
  the lidar keyframe's own timestamp).
- Agents: box centre and yaw in the current ego frame; velocity by the devkit's
  `box_velocity` (centred difference over prev/next annotation, `max_time_diff` 1.5 s,
  doubled for the centred case, one-sided at a chain end, NaN when neither or the gap is too
  long), rotated into the ego frame; the future: `sample_annotation.next` chain, 6 steps,
  positions and yaw in the current ego frame, a step valid only while the chain's
  annotation lies on the k-th next keyframe of the same scene (a gap ends the future).
- Lanes: dividers (road_divider, lane_divider), ped crossings (closed outline) and road
  boundaries (rings of the union of road_segment and lane polygons) as polylines clipped to
  VAD's range (x in [-30, 30], y in [-15, 15]); a clipped element that falls apart into
  several pieces gives one row per piece (element_token `<token>`, `<token>#1`, ...).
- Cameras: 6 views; cam2ego maps camera coordinates into the sample's current ego frame via
  the ego pose at the camera's own timestamp (ego motion between camera and lidar included).
"""
from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlp.contracts import AGENT_X_RANGE_M, AGENT_Y_RANGE_M
from vlp.errors import VLPError
from vlp.log import get_logger, progress as progress_bar

logger = get_logger(__name__)

FORMAT_VERSION = 2  # bump by hand when the tables' content or meaning changes
TABLE_NAMES: tuple[str, ...] = ("samples", "agents", "lanes", "cameras")
COMMANDS: tuple[str, ...] = ("right", "left", "straight")  # index = command_id (VAD's order)


@dataclass
class TablesConfig:
    fut_steps: int = 6                     # future keyframes (3 s at 2 Hz)
    x_range: tuple = AGENT_X_RANGE_M       # m, ego frame, forward: agents' in_range, lanes clipped (vlp/contracts.py)
    y_range: tuple = AGENT_Y_RANGE_M       # m, ego frame, left
    max_time_diff: float = 1.5             # s, devkit box_velocity (doubled for centred differences)
    command_threshold: float = 2.0         # m, |y| of the last valid future point for left/right
    hist_steps: int = 4                    # previous keyframes in ego_hist_traj (2 s at 2 Hz)
    status_min_gap: float = 0.1            # s, the past pose a velocity is taken from lies at least this far back
    boundary_chunk: int = 64               # vertices per piece of a boundary ring (clip speed only)


# --------------------------------------------------------------------------------------------
# small helpers

class _Log:
    """Collects warnings (logged as `warning: ...`) and per-stage wall times."""

    STAGES = 10  # read, fingerprint, samples, agents, cameras, lanes, 4 writes

    def __init__(self, progress: bool):
        self.progress = progress
        self.bar = progress_bar(total=self.STAGES, desc="build tables", unit="stage", disable=not progress, leave=False)
        self.warnings: list[str] = []
        self.timings: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t = time.perf_counter()
        self._c = time.process_time()

    def warn(self, msg: str) -> None:
        self.warnings.append(msg)
        logger.warning("warning: %s", msg)

    def info(self, msg: str) -> None:
        if self.progress:
            self.bar.close()
            logger.info(msg)

    def lap(self, stage: str) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        self.timings[stage] = round(self.timings.get(stage, 0.0) + now - self._t, 4)
        self.cpu[stage] = round(self.cpu.get(stage, 0.0) + cpu - self._c, 4)
        self._t, self._c = now, cpu
        self.bar.set_postfix_str(f"{stage} done")
        self.bar.update(1)


def _fsl(values: np.ndarray, *shape: int):
    """numpy `(N, *shape)` -> nested Arrow fixed_size_list (DuckDB FLOAT[a][b] ...)."""
    import pyarrow as pa

    arr = pa.array(np.ascontiguousarray(values).reshape(-1))
    for n in reversed(shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


def _tables_dir(work: str | os.PathLike) -> Path:
    return Path(work) / "tables"


def _build_cmd(work: Any, dataroot: Any = None, version: str | None = None) -> str:
    d = dataroot if dataroot is not None else "DATAROOT"
    v = f" --version {version}" if version else ""
    return f"python cli.py build-tables --dataroot {d}{v} --work {work}"


def _stats_columns(table) -> list[str]:
    """Columns to write Parquet min/max statistics for: all but float columns holding NaN.

    Parquet statistics leave NaN out, and DuckDB (2.0.1) then folds `isnan(vx)` to false from
    the row group's min/max: without statistics on those columns, SQL sees the NaNs."""
    import pyarrow as pa
    import pyarrow.compute as pc

    out = []
    for name, col in zip(table.column_names, table.columns):
        if pa.types.is_floating(col.type) and len(col) and pc.any(pc.is_nan(col)).as_py():
            continue
        out.append(name)
    return out


# --------------------------------------------------------------------------------------------
# fingerprint, ensure, load

def input_fingerprint(dataroot: str | os.PathLike, version: str, cfg: TablesConfig | None = None,
                      known: dict[str, str] | None = None) -> tuple[str, dict[str, str]]:
    """-> (fingerprint hex, {input file (relative): sha256}). Content only, no file times.

    `known` holds hashes already computed from the bytes read (the reader's), reused as is."""
    from data.io import fingerprint, sha256_file
    from data.nuscenes import input_files
    from data.splits import OFFICIAL_SPLITS

    root = Path(dataroot)
    cfg = cfg or TablesConfig()
    files: dict[str, str] = {}
    for p in input_files(root, version):
        if not p.is_file():
            continue  # a missing table is reported by the reader with its name
        rel = str(p.relative_to(root))
        files[rel] = known[rel] if known and rel in known else sha256_file(p)
    if not (root / version / "vlp_splits.json").is_file() and OFFICIAL_SPLITS.is_file():
        files["<toolkit>/data/nuscenes_splits.json"] = sha256_file(OFFICIAL_SPLITS)
    import shapely

    # GEOS decides the boundary rings (their order names `boundary-<n>`), so its version is an input
    fp = fingerprint({"format": FORMAT_VERSION, "version": version, "config": asdict(cfg), "files": files,
                      "geos": shapely.geos_version_string})
    return fp, files


def read_manifest(work: str | os.PathLike, dataroot: Any = None, version: str | None = None) -> dict | None:
    """WORK/tables/manifest.json (None when absent); VLPError naming it and the rebuild when it is
    unreadable, another kind, or of a format this version does not read."""
    from vlp.manifest import read_manifest as _read

    return _read(_tables_dir(work) / "manifest.json", "tables", FORMAT_VERSION,
                 f"rebuild with `{_build_cmd(work, dataroot, version)} --force`", required=False)


def tables_range(work: str | os.PathLike) -> tuple[tuple[float, float], tuple[float, float], Path]:
    """-> (x_range, y_range, manifest path): the range the tables were built with (agents'
    `in_range`, lanes clipped to it). A manifest that records none holds the default range."""
    from vlp.manifest import read_manifest as _read

    path = _tables_dir(work) / "manifest.json"
    man = _read(path, "tables", FORMAT_VERSION, f"rebuild with `{_build_cmd(work)} --force`",
                missing=f"missing, the tables in {path.parent} are incomplete; run `{_build_cmd(work)}` first")
    cfg = man.get("config") or {}
    x, y = cfg.get("x_range", AGENT_X_RANGE_M), cfg.get("y_range", AGENT_Y_RANGE_M)
    return (float(x[0]), float(x[1])), (float(y[0]), float(y[1])), path


def tables_status(dataroot: str | os.PathLike, version: str | None, work: str | os.PathLike,
                  cfg: TablesConfig | None = None) -> tuple[bool, str, str, str]:
    """-> (up to date?, reason, resolved version, current fingerprint)."""
    from data.nuscenes import resolve_version

    version = resolve_version(dataroot, version)
    fp, _ = input_fingerprint(dataroot, version, cfg)
    try:
        man = read_manifest(work)
    except VLPError as e:  # a damaged or foreign manifest: stale, rebuilt
        return False, str(e), version, fp
    if man is None:
        return False, "no manifest.json", version, fp
    if man.get("fingerprint") != fp:
        return False, "inputs changed (fingerprint differs)", version, fp
    missing = [n for n in TABLE_NAMES if not (_tables_dir(work) / f"{n}.parquet").is_file()]
    if missing:
        return False, f"missing {', '.join(missing)}", version, fp
    return True, "up to date", version, fp


def ensure_tables(dataroot: str | os.PathLike, version: str | None, work: str | os.PathLike,
                  progress: bool = True, force: bool = False, cfg: TablesConfig | None = None,
                  jobs: int | None = None) -> Path:
    """Build WORK/tables when missing or stale (or `force`); otherwise a no-op that says so."""
    ok, reason, version, fp = tables_status(dataroot, version, work, cfg)
    out = _tables_dir(work)
    if ok and not force:
        if progress:
            logger.info(f"tables in {out} are up to date (fingerprint {fp[:12]}); nothing to do")
        return out
    if progress:
        logger.info(f"building tables in {out} ({'forced' if ok else reason})")
    build_tables(dataroot, version, work, progress=progress, cfg=cfg, jobs=jobs)
    return out


def load_table(work: str | os.PathLike, name: str, columns: list[str] | None = None):
    """WORK/tables/<name>.parquet -> pyarrow.Table (VLPError naming the file and the command to run)."""
    import pyarrow.parquet as pq

    if name not in TABLE_NAMES:
        raise VLPError(f"unknown table {name!r} (tables: {', '.join(TABLE_NAMES)})")
    d = _tables_dir(work)
    path = d / f"{name}.parquet"
    if not path.is_file():
        raise VLPError(f"{path}: table {name!r} not built; run `{_build_cmd(work)}` first")
    if not (d / "manifest.json").is_file():
        raise VLPError(f"{d / 'manifest.json'}: missing, the tables in {d} are incomplete; "
                       f"run `{_build_cmd(work)}` first")
    try:
        return pq.read_table(path, columns=columns)
    except (KeyError, ValueError) as e:  # unknown column
        raise VLPError(f"{path}: table {name!r}: {e}") from None
    except OSError as e:
        raise VLPError(f"{path}: table {name!r} unreadable ({e}); rerun `{_build_cmd(work)} --force`") from None


# --------------------------------------------------------------------------------------------
# the build

@dataclass
class _Samples:
    rows: np.ndarray          # (S,) row in db sample table, in output order
    scene_of: np.ndarray      # (S,) scene row
    frame_idx: np.ndarray     # (S,)
    nextk: np.ndarray         # (S, K) output positions of the k-th next keyframe, -1 past the end
    prev: np.ndarray          # (S,) output position of the previous keyframe, -1 at the start
    pos_of_row: np.ndarray    # (n_sample_rows,) output position, -1 for dropped samples
    ego_t: np.ndarray = field(default=None)  # (S, 3) LIDAR_TOP keyframe ego translation (global)
    ego_q: np.ndarray = field(default=None)  # (S, 4)
    ego_R: np.ndarray = field(default=None)  # (S, 3, 3)
    lidar_sd: np.ndarray = field(default=None)  # (S,) sample_data row of LIDAR_TOP


AGENT_TABLES = ("attribute", "category", "instance", "sample", "sample_annotation", "visibility")
PARALLEL_MIN_BYTES = 64 << 20  # auto jobs: the agents worker pays off from a sample_annotation.json this big


def _auto_jobs(root: Path, version: str) -> int:
    p = root / version / "sample_annotation.json"
    big = p.is_file() and p.stat().st_size >= PARALLEL_MIN_BYTES
    return 2 if big and (os.cpu_count() or 1) >= 2 else 1


def _write_table(out: Path, name: str, t, fp: str) -> dict:
    from data.io import sha256_file, write_parquet_atomic

    path = out / f"{name}.parquet"
    md = dict(t.schema.metadata or {})
    md[b"vlp_fingerprint"] = fp.encode()
    t = t.replace_schema_metadata(md)
    write_parquet_atomic(path, t, row_group_size=1 << 17, write_statistics=_stats_columns(t))
    nan_v = int(pc_nan_count(t.column("vx"))) if name == "agents" else None
    return {"file": path.name, "rows": t.num_rows, "sha256": sha256_file(path), "nan_velocity": nan_v}


def pc_nan_count(col) -> int:
    import pyarrow.compute as pc

    return int(pc.sum(pc.is_nan(col).cast("int64")).as_py() or 0) if len(col) else 0


def build_tables(dataroot: str | os.PathLike, version: str | None, work: str | os.PathLike,
                 progress: bool = True, cfg: TablesConfig | None = None, jobs: int | None = None) -> dict:
    """Build all four tables and the manifest (written last). Returns the manifest.

    `jobs` = 2 builds the agents table (the JSON of ~1.2M annotations and their futures) in a
    worker process while this one builds samples, cameras and lanes; 1 does all here. Default:
    2 when sample_annotation.json is large (>= 64 MiB) and there are two cores. The tables are
    identical either way.
    """
    from data import nuscenes
    from vlp.manifest import write_manifest

    cfg = cfg or TablesConfig()
    root = Path(dataroot)
    version = nuscenes.resolve_version(root, version)
    nuscenes.require_tables(root, version)
    jobs = _auto_jobs(root, version) if jobs is None else max(1, int(jobs))
    out = _tables_dir(work)
    log = _Log(progress)
    t0 = time.perf_counter()
    # A rebuild first withdraws the old commit marker: a crash midway leaves no manifest
    # pointing at a mix of old and new tables.
    (out / "manifest.json").unlink(missing_ok=True)

    here = [t for t in nuscenes.TABLES if jobs == 1 or t not in AGENT_TABLES or t == "sample"]
    db = nuscenes.load(root, version, progress=progress, keyframes_only=True, tables=here)  # hashes what it parses
    log.lap("read")
    fp, files = input_fingerprint(root, version, cfg, known=db.hashes)
    log.lap("fingerprint")

    scenes = _scene_info(db, log)
    smp = _order_samples(db, scenes, cfg, log)
    sd = _keyframe_sample_data(db, smp, log)
    samples = _samples_table(db, scenes, smp, sd, cfg, log)
    log.lap("samples")
    entries: dict[str, dict] = {}
    worker = None
    try:
        if jobs == 1:
            entries["agents"] = _write_table(out, "agents", _agents_table(db, smp, cfg, log), fp)
            log.lap("agents")
        else:
            worker = _start_agents_worker(root, version, smp, cfg, out, fp, files)
        cameras = _cameras_table(db, smp, sd, log)
        log.lap("cameras")
        lanes, map_hashes = _lanes_table(root, samples, cfg, log)
        log.lap("lanes")
        for rel, h in map_hashes.items():
            if files.get(rel) != h:
                raise VLPError(f"{rel}: changed while the tables were being built; run the command again")
        del db
        for name, t in (("samples", samples), ("lanes", lanes), ("cameras", cameras)):
            entries[name] = _write_table(out, name, t, fp)
            log.lap(f"write {name}")
        if worker is not None:
            res = _finish_agents_worker(worker)
            worker = None
            log.warnings += res["warnings"]
            for k, v in res["timings"].items():
                log.timings[f"worker: {k}"] = v
            for k, v in res["cpu"].items():
                log.cpu[f"worker: {k}"] = v
            entries["agents"] = res["entry"]
            log.lap("wait for agents")
    finally:
        if worker is not None:  # an error here: stop the worker, it must not outlive the build
            worker[0].terminate()
            worker[0].join()
    nan_v = entries["agents"].pop("nan_velocity")
    for e in entries.values():
        e.pop("nan_velocity", None)
    manifest = {
        "format": FORMAT_VERSION,
        "fingerprint": fp,
        "dataroot": str(root.resolve()),
        "version": version,
        "config": asdict(cfg),
        "inputs": files,
        "tables": {n: entries[n] for n in TABLE_NAMES},
        "stats": {"scenes": len(set(samples.column("scene_token").to_pylist())),
                  "agents_nan_velocity": nan_v},
        "warnings": log.warnings,
        "jobs": jobs,
        "timings_s": log.timings,
        "cpu_s": log.cpu,  # CPU time per stage (its process, all threads): the load-independent figure
        "total_s": round(time.perf_counter() - t0, 3),
    }
    manifest = write_manifest(out / "manifest.json", manifest, "tables")
    log.info(f"tables written to {out}: " + ", ".join(f"{n} {manifest['tables'][n]['rows']} rows"
                                                      for n in TABLE_NAMES) + f" in {manifest['total_s']:.1f} s")
    return manifest


def _start_agents_worker(root: Path, version: str, smp: "_Samples", cfg: TablesConfig, out: Path, fp: str,
                         files: dict[str, str]):
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # a fresh interpreter: forking a process with Arrow threads is unsafe
    recv, send = ctx.Pipe(duplex=False)
    payload = {"pos_of_row": smp.pos_of_row, "nextk": smp.nextk, "ego_R": smp.ego_R, "ego_t": smp.ego_t}
    want = {f"{version}/{t}.json": files.get(f"{version}/{t}.json") for t in AGENT_TABLES}
    p = ctx.Process(target=_agents_worker, args=(str(root), version, payload, asdict(cfg), str(out), fp, want, send),
                    name="vlp-agents", daemon=True)
    p.start()
    send.close()
    return p, recv


def _finish_agents_worker(worker) -> dict:
    p, recv = worker
    try:
        res = recv.recv()
    except EOFError:
        p.join()
        raise VLPError(f"the agents worker process died (exit code {p.exitcode}; out of memory?); "
                       "rerun build-tables with --jobs 1") from None
    p.join()
    if "error" in res:
        raise VLPError(res["error"])
    if "crash" in res:
        raise RuntimeError(f"agents worker failed:\n{res['crash']}")
    return res


def _agents_worker(root: str, version: str, payload: dict, cfg: dict, out: str, fp: str,
                   want: dict[str, str], conn) -> None:
    """Worker process: read the annotation tables, build agents, write agents.parquet atomically."""
    import traceback

    from data import nuscenes

    try:
        log = _Log(progress=False)
        cfg_ = TablesConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
        db = nuscenes.load(root, version, progress=False, tables=AGENT_TABLES)
        for rel, h in db.hashes.items():
            if want.get(rel) != h:
                raise VLPError(f"{rel}: changed while the tables were being built; run the command again")
        log.lap("read")
        smp = _Samples(rows=np.zeros(0, np.int64), scene_of=np.zeros(0, np.int64), frame_idx=np.zeros(0, np.int64),
                       prev=np.zeros(0, np.int64), nextk=payload["nextk"], pos_of_row=payload["pos_of_row"],
                       ego_t=payload["ego_t"], ego_R=payload["ego_R"])
        agents = _agents_table(db, smp, cfg_, log)
        del db
        log.lap("agents")
        entry = _write_table(Path(out), "agents", agents, fp)
        log.lap("write agents")
        conn.send({"entry": entry, "warnings": log.warnings, "timings": log.timings, "cpu": log.cpu})
    except VLPError as e:
        conn.send({"error": str(e)})
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send({"crash": traceback.format_exc()})
    finally:
        conn.close()


# -- scenes and samples ---------------------------------------------------------------------

@dataclass
class _Scenes:
    names: list[str]
    tokens: list[str]
    location: list[str]   # per scene row
    city: list[str]
    split: list[str]
    lists: dict | None
    lists_source: str


def _scene_info(db, log: _Log) -> _Scenes:
    from data.nuscenes import LOCATIONS
    from data.splits import load_split_lists, scene_split_names

    names = db.strings("scene", "name")
    tokens = db.strings("scene", "token")
    db.index("scene")
    log_rows = db.refs("scene", "log_token", "log")
    locs_by_log = db.strings("log", "location")
    location = [locs_by_log[i] for i in log_rows]
    for j, loc in enumerate(location):
        if loc not in LOCATIONS:
            lr = int(log_rows[j])
            n_bad = sum(1 for l in location if l not in LOCATIONS)
            raise VLPError(f"{db.file('log')}: token {db.records['log'][lr]['token']!r} field 'location': "
                           f"unknown location {loc!r} (scene {names[j]!r}; known: {', '.join(LOCATIONS)})"
                           + (f" ({n_bad} scenes like this)" if n_bad > 1 else ""))
    city = [LOCATIONS[l] for l in location]
    try:
        lists, source = load_split_lists(db.dataroot, db.version)
        split = scene_split_names(names, lists, db.version)
        unlisted = sum(1 for s in split if not s)
        if unlisted:
            log.warn(f"{unlisted} of {len(names)} scenes are in no split of {source}; their split is ''")
    except VLPError as e:
        log.warn(f"{e}; the split column is '' for every scene")
        lists, source, split = None, "", [""] * len(names)
    return _Scenes(names, tokens, location, city, split, lists, source)


def _order_samples(db, scenes: _Scenes, cfg: TablesConfig, log: _Log) -> _Samples:
    """Walk each scene's keyframe chain (first_sample_token, sample.next) -> output order."""
    n_rows = len(db.records["sample"])
    scene_of_row = db.refs("sample", "scene_token", "scene")
    nxt_row = db.refs("sample", "next", "sample", allow_empty=True)
    sidx = db.index("sample")
    first = db.values("scene", "first_sample_token")
    rows: list[int] = []
    scene_of: list[int] = []
    frame: list[int] = []
    empty: list[str] = []
    for j, tok in enumerate(first):
        if tok == "" or tok is None:
            empty.append(scenes.names[j])
            continue
        if tok not in sidx:
            raise VLPError(f"{db.file('scene')}: token {scenes.tokens[j]!r} field 'first_sample_token': "
                           f"sample {tok!r} does not exist")
        r = sidx[tok]
        k = 0
        while r >= 0:
            if scene_of_row[r] != j:
                rec = db.records["sample"][r]
                raise VLPError(f"{db.file('sample')}: token {rec['token']!r} field 'scene_token': the sample is "
                               f"in the keyframe chain of scene {scenes.names[j]!r} but names another scene")
            if k > n_rows:
                raise VLPError(f"{db.file('sample')}: scene {scenes.names[j]!r}: the sample.next chain has a cycle")
            rows.append(r)
            scene_of.append(j)
            frame.append(k)
            k += 1
            r = int(nxt_row[r])
    if empty:
        log.warn(f"skipped {len(empty)} empty scene(s) with no keyframes: {', '.join(empty[:5])}"
                 + (" ..." if len(empty) > 5 else ""))
    rows_a = np.asarray(rows, dtype=np.int64)
    pos_of_row = np.full(n_rows, -1, dtype=np.int64)
    pos_of_row[rows_a] = np.arange(len(rows_a))
    if len(rows_a) != len(set(rows)):
        raise VLPError(f"{db.file('sample')}: some samples lie in the keyframe chains of several scenes")
    orphans = n_rows - len(rows_a)
    if orphans:
        log.warn(f"skipped {orphans} sample(s) that no scene's keyframe chain reaches")
    s = len(rows_a)
    nxt = np.where(nxt_row[rows_a] >= 0, pos_of_row[np.maximum(nxt_row[rows_a], 0)], -1)
    nextk = np.full((s, cfg.fut_steps), -1, dtype=np.int64)
    cur = nxt
    for k in range(cfg.fut_steps):
        nextk[:, k] = cur
        cur = np.where(cur >= 0, nxt[np.maximum(cur, 0)], -1)
    prev = np.full(s, -1, dtype=np.int64)
    has = nxt >= 0
    prev[nxt[has]] = np.flatnonzero(has)
    return _Samples(rows=rows_a, scene_of=np.asarray(scene_of, dtype=np.int64),
                    frame_idx=np.asarray(frame, dtype=np.int64), nextk=nextk, prev=prev, pos_of_row=pos_of_row)


@dataclass
class _KeySD:
    rows: np.ndarray      # keyframe sample_data rows (kept samples only)
    pos: np.ndarray       # output sample position of each
    channel: list[str]
    ego_t: np.ndarray     # (n, 3)
    ego_q: np.ndarray     # (n, 4)
    cs_rows: np.ndarray   # calibrated_sensor row


def _keyframe_sample_data(db, smp: _Samples, log: _Log) -> _KeySD:
    from data.geometry import quat_to_matrix
    from data.nuscenes import CAMERAS, LIDAR

    key = np.asarray(db.values("sample_data", "is_key_frame"), dtype=bool)
    rows = np.flatnonzero(key)
    srow = db.refs("sample_data", "sample_token", "sample", rows=rows)
    pos = smp.pos_of_row[srow]
    keep = pos >= 0
    rows, pos = rows[keep], pos[keep]
    cs = db.refs("sample_data", "calibrated_sensor_token", "calibrated_sensor", rows=rows)
    sensor_of_cs = db.refs("calibrated_sensor", "sensor_token", "sensor")
    channels = db.strings("sensor", "channel")
    channel = [channels[sensor_of_cs[c]] for c in cs]
    wanted = set(CAMERAS) | {LIDAR}
    sel = np.asarray([c in wanted for c in channel], dtype=bool)
    rows, pos, cs = rows[sel], pos[sel], cs[sel]
    channel = [c for c, k in zip(channel, sel) if k]
    ep = db.refs("sample_data", "ego_pose_token", "ego_pose", rows=rows)
    ego_t = db.floats("ego_pose", "translation", 3, rows=ep)
    ego_q = db.quats("ego_pose", "rotation", rows=ep)
    # the sample's ego frame: its LIDAR_TOP keyframe
    s = len(smp.rows)
    is_lidar = np.asarray([c == LIDAR for c in channel], dtype=bool)
    lid = np.flatnonzero(is_lidar)
    counts = np.bincount(pos[lid], minlength=s)
    if (counts == 0).any():
        p = int(np.flatnonzero(counts == 0)[0])
        tok = db.records["sample"][smp.rows[p]]["token"]
        raise VLPError(f"{db.file('sample_data')}: sample {tok!r} has no LIDAR_TOP keyframe "
                       f"(field 'sample_token'; {int((counts == 0).sum())} samples like this); "
                       "the ego frame is the LIDAR_TOP keyframe's ego pose")
    if (counts > 1).any():
        p = int(np.flatnonzero(counts > 1)[0])
        tok = db.records["sample"][smp.rows[p]]["token"]
        raise VLPError(f"{db.file('sample_data')}: sample {tok!r} has {counts[p]} LIDAR_TOP keyframes "
                       "(field 'is_key_frame'); expected one")
    lidar_sd = np.empty(s, dtype=np.int64)
    lidar_sd[pos[lid]] = lid
    smp.lidar_sd = lidar_sd
    smp.ego_t = ego_t[lidar_sd]
    smp.ego_q = ego_q[lidar_sd]
    smp.ego_R = quat_to_matrix(smp.ego_q)
    return _KeySD(rows=rows, pos=pos, channel=channel, ego_t=ego_t, ego_q=ego_q, cs_rows=cs)


def _samples_table(db, scenes: _Scenes, smp: _Samples, sd: _KeySD, cfg: TablesConfig, log: _Log):
    import json

    import pyarrow as pa

    from data.ego_status import CAN_BUS_FIELDS
    from data.geometry import make_transform, matrix_yaw
    from data.splits import SPLITS_META_KEY, SPLITS_SOURCE_META_KEY

    s = len(smp.rows)
    ts = db.floats("sample", "timestamp").astype(np.int64)[smp.rows]
    R, t = smp.ego_R, smp.ego_t
    fut, mask = _future_in_frame(t[smp.nextk.clip(0)], smp.nextk >= 0, R, t)  # (S,K,3), (S,K)
    fut_xy = fut[..., :2]
    n_valid = mask.sum(axis=1)
    last = np.where((n_valid > 0)[:, None], fut_xy[np.arange(s), np.maximum(n_valid - 1, 0)], 0.0)  # (S, 2)
    cmd_id = command_ids(last[:, 1], cfg.command_threshold)
    yaw = matrix_yaw(R)
    prev, nxt = smp.prev, smp.nextk[:, 0]
    has_p, has_n = prev >= 0, nxt >= 0
    ego = _past_ego_motion(db, smp, sd, cfg)
    lid_rows = sd.rows[smp.lidar_sd]
    lidar2ego = make_transform(db.quats("calibrated_sensor", "rotation", rows=sd.cs_rows[smp.lidar_sd]),
                               db.floats("calibrated_sensor", "translation", 3, rows=sd.cs_rows[smp.lidar_sd]))

    sample_tok = np.asarray(db.strings("sample", "token"), dtype=object)[smp.rows]
    prev_tok = np.where(has_p, sample_tok[np.maximum(prev, 0)], "")
    next_tok = np.where(has_n, sample_tok[np.maximum(nxt, 0)], "")
    sc = smp.scene_of
    col = lambda lst: [lst[i] for i in sc]  # noqa: E731
    table = pa.table({
        "sample_token": pa.array(sample_tok.tolist(), pa.string()),
        "scene_token": pa.array(col(scenes.tokens), pa.string()),
        "scene_name": pa.array(col(scenes.names), pa.string()),
        "location": pa.array(col(scenes.location), pa.string()),
        "city": pa.array(col(scenes.city), pa.string()),
        "split": pa.array(col(scenes.split), pa.string()),
        "timestamp": pa.array(ts, pa.int64()),
        "frame_idx": pa.array(smp.frame_idx.astype(np.int32)),
        "ego_translation": _fsl(t.astype(np.float64), 3),
        "ego_rotation": _fsl(smp.ego_q.astype(np.float64), 4),
        "ego_yaw": pa.array(yaw.astype(np.float64)),
        "ego_fut_traj": _fsl(np.where(mask[..., None], fut_xy, 0.0).astype(np.float32), cfg.fut_steps, 2),
        "ego_fut_mask": _fsl(mask, cfg.fut_steps),
        "command": pa.array([COMMANDS[i] for i in cmd_id], pa.string()),
        "command_id": pa.array(cmd_id.astype(np.int8)),
        "fut_valid": pa.array(mask.all(axis=1)),
        "ego_status": _fsl(ego.ego_status.astype(np.float32), 6),
        "ego_status_valid": pa.array(ego.valid),
        "can_bus": _fsl(ego.can_bus.astype(np.float32), len(CAN_BUS_FIELDS)),
        "ego_hist_traj": _fsl(ego.hist_traj.astype(np.float32), cfg.hist_steps, 2),
        "ego_hist_mask": _fsl(ego.hist_mask, cfg.hist_steps),
        "prev_sample_token": pa.array(prev_tok.tolist(), pa.string()),
        "next_sample_token": pa.array(next_tok.tolist(), pa.string()),
        "lidar_sample_data_token": pa.array(
            [db.records["sample_data"][sd.rows[i]]["token"] for i in smp.lidar_sd], pa.string()),
        "lidar_filename": pa.array(db.values("sample_data", "filename", rows=lid_rows), pa.string()),
        "lidar2ego": _fsl(lidar2ego.reshape(-1, 16).astype(np.float32), 16),
    })
    md = {SPLITS_META_KEY: json.dumps(scenes.lists or {}).encode(),
          SPLITS_SOURCE_META_KEY: scenes.lists_source.encode()}
    return table.replace_schema_metadata(md)


def _past_ego_motion(db, smp: _Samples, sd: _KeySD, cfg: TablesConfig):
    """ego_status / can_bus / history of every keyframe from its own and earlier ego poses:
    the previous keyframes' and those of the scene's LIDAR_TOP sweeps (data/ego_status.py)."""
    from data.ego_status import past_ego_motion
    from data.geometry import quat_to_matrix
    from data.nuscenes import LIDAR

    key_ts = db.floats("sample_data", "timestamp", rows=sd.rows[smp.lidar_sd]).astype(np.int64)
    is_key = np.asarray(db.values("sample_data", "is_key_frame"), dtype=bool)
    rows = np.flatnonzero(~is_key)
    if len(rows):
        cs = db.refs("sample_data", "calibrated_sensor_token", "calibrated_sensor", rows=rows)
        lidar_cs = np.asarray([c == LIDAR for c in db.strings("sensor", "channel")], dtype=bool)[
            db.refs("calibrated_sensor", "sensor_token", "sensor")]
        rows = rows[lidar_cs[cs]]
    pos = smp.pos_of_row[db.refs("sample_data", "sample_token", "sample", rows=rows)] if len(rows) else rows
    rows = rows[pos >= 0]  # sweeps of dropped samples do not count
    pos = pos[pos >= 0]
    ep = db.refs("sample_data", "ego_pose_token", "ego_pose", rows=rows)
    sw_t = db.floats("ego_pose", "translation", 3, rows=ep)
    sw_R = quat_to_matrix(db.quats("ego_pose", "rotation", rows=ep)) if len(ep) else np.zeros((0, 3, 3))
    sw_ts = db.floats("sample_data", "timestamp", rows=rows).astype(np.int64)
    return past_ego_motion(smp.ego_t, smp.ego_R, key_ts, smp.scene_of, smp.prev, sw_t, sw_R, sw_ts,
                           smp.scene_of[pos], hist_steps=cfg.hist_steps, min_gap=cfg.status_min_gap,
                           max_dt=cfg.max_time_diff)


def command_ids(last_y: np.ndarray, threshold: float = 2.0) -> np.ndarray:
    """VAD's command rule on the last valid future point's lateral offset (ego frame, y left):
    y >= threshold -> 1 (left), y <= -threshold -> 0 (right), else 2 (straight)."""
    last_y = np.asarray(last_y, dtype=np.float64)
    return np.where(last_y >= threshold, 1, np.where(last_y <= -threshold, 0, 2)).astype(np.int64)


def _future_in_frame(points: np.ndarray, valid: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Global points `(N, K, 3)` into frames (R `(N,3,3)`, t `(N,3)`); -> (points `(N,K,3)`, mask `(N,K)`).
    The mask is cumulative: a step is valid only if all steps before it are."""
    d = points - t[:, None, :]                                   # (N, K, 3)
    # R^T d, written out: einsum over (N, 3, 3) x (N, K, 3) is several times slower
    loc = np.stack([d[..., 0] * R[:, None, 0, i] + d[..., 1] * R[:, None, 1, i] + d[..., 2] * R[:, None, 2, i]
                    for i in range(3)], axis=-1)                 # (N, K, 3)
    mask = np.cumprod(valid, axis=1).astype(bool)
    loc[~mask] = 0.0
    return loc, mask


# -- agents ---------------------------------------------------------------------------------

def box_velocity_global(trans: np.ndarray, times: np.ndarray, prev: np.ndarray, nxt: np.ndarray,
                        max_time_diff: float = 1.5) -> np.ndarray:
    """The devkit's `NuScenes.box_velocity`, vectorised: `(A, 3)` global velocity, NaN when undefined.

    trans `(A, 3)`, times `(A,)` seconds (the annotations' sample timestamps), prev/nxt `(A,)`
    annotation rows (-1 when absent). Centred difference when both neighbours exist (allowed gap
    2 * max_time_diff), one-sided at a chain end (gap max_time_diff), NaN when neither exists
    or the gap is larger.
    """
    a = np.arange(len(trans))
    has_p, has_n = prev >= 0, nxt >= 0
    first = np.where(has_p, prev, a)
    last = np.where(has_n, nxt, a)
    dt = times[last] - times[first]
    limit = np.where(has_p & has_n, 2 * max_time_diff, max_time_diff)
    ok = (has_p | has_n) & (dt <= limit) & (dt > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = (trans[last] - trans[first]) / np.where(ok, dt, 1.0)[:, None]
    return np.where(ok[:, None], v, np.nan)


def _agents_table(db, smp: _Samples, cfg: TablesConfig, log: _Log):
    import pyarrow as pa

    from data.geometry import quat_x_axis
    from data.labels import category_to_detection_name
    from vlp.contracts import in_range as agent_in_range

    T = "sample_annotation"
    n = len(db.records[T])
    if n == 0:  # valid (nuScenes' v1.0-test has none): an empty agents table, no ALP object prompts
        log.warn(f"{db.file(T)} holds no annotations: the agents table is empty, so there are no ALP object "
                 "prompts, no occupancy of objects and no collisions to count")
    srow = db.refs(T, "sample_token", "sample")
    pos = smp.pos_of_row[srow]
    kept = pos >= 0
    if not kept.all():
        log.warn(f"skipped {int((~kept).sum())} annotation(s) of samples outside every scene's keyframe chain")
    trans = db.floats(T, "translation", 3)
    size = db.floats(T, "size", 3)            # (w, l, h)
    if (size < 0).any():
        j = int(np.flatnonzero((size < 0).any(axis=1))[0])
        raise db._bad(T, j, "size", f"negative box size {db.records[T][j]['size']!r}", int((size < 0).any(axis=1).sum()))
    quat = db.quats(T, "rotation")
    pn_rows = db.refs(T, ["prev", "next"], T, allow_empty=True)  # one lookup pass for both
    prev, nxt = pn_rows[:n], pn_rows[n:]
    inst = db.refs(T, "instance_token", "instance")
    cat_of_inst = db.refs("instance", "category_token", "category")
    cat_names = db.strings("category", "name")
    cat = cat_of_inst[inst]
    n_lidar = db.floats(T, "num_lidar_pts").astype(np.int64)
    n_radar = db.floats(T, "num_radar_pts").astype(np.int64) if n and "num_radar_pts" in db.records[T][0] \
        else np.zeros(n, dtype=np.int64)
    vis_vals = db.values(T, "visibility_token") if n and "visibility_token" in db.records[T][0] else [""] * n
    vis_names = {r.get("token"): r.get("level", "") for r in db.records["visibility"]}
    vis_set = sorted(set(vis_vals), key=str)
    unknown_vis = {v for v in vis_set if v not in vis_names and v != ""}
    if unknown_vis:
        j = next(i for i, v in enumerate(vis_vals) if v in unknown_vis)
        raise db._bad(T, j, "visibility_token", f"visibility {vis_vals[j]!r} does not exist")
    vis_code = {v: k for k, v in enumerate(vis_set)}
    vis_idx = np.fromiter(map(vis_code.__getitem__, vis_vals), dtype=np.int64, count=n)
    vis_int_u = np.asarray([int(v) if str(v).isdigit() else -1 for v in vis_set], dtype=np.int8)
    vis_lvl_u = [vis_names.get(v, "") for v in vis_set]
    attr_names = {r.get("token"): r.get("name", "") for r in db.records["attribute"]}
    at_keys = list(map(tuple, db.values(T, "attribute_tokens"))) if n and "attribute_tokens" in db.records[T][0] \
        else [()] * n
    at_set = list(set(at_keys))
    bad_at = [k for k in at_set if any(a not in attr_names for a in k)]
    if bad_at:
        j = at_keys.index(bad_at[0])
        a = next(a for a in bad_at[0] if a not in attr_names)
        raise db._bad(T, j, "attribute_tokens", f"attribute {a!r} does not exist")
    at_code = {k: i for i, k in enumerate(at_set)}
    at_idx = np.fromiter(map(at_code.__getitem__, at_keys), dtype=np.int64, count=n)
    at_str_u = [",".join(attr_names[a] for a in k) for k in at_set]
    del vis_vals, at_keys
    db.release(T)  # every field is extracted: drop the ~1M record dicts (the largest share of memory)

    # velocity: devkit rule in global coordinates, NaN when undefined
    times = db.floats("sample", "timestamp")[srow] * 1e-6
    v_g = box_velocity_global(trans, times, prev, nxt, cfg.max_time_diff)
    nan_v = int(np.isnan(v_g[kept, 0]).sum())
    if nan_v:
        log.warn(f"{nan_v} of {int(kept.sum())} annotations have no velocity (no prev/next annotation within "
                 f"{cfg.max_time_diff} s): vx, vy are NaN")

    # keep annotations of kept samples, in output-sample order
    order = np.flatnonzero(kept)
    order = order[np.argsort(pos[order], kind="stable")]
    p = pos[order]
    R = smp.ego_R[p]                     # (A, 3, 3) current ego rotation
    et = smp.ego_t[p]                    # (A, 3)
    bx = quat_x_axis(quat)               # (n, 3) every box's x axis (global)
    loc = np.einsum("aji,aj->ai", R, trans[order] - et)                   # (A, 3)
    yaw = _rel_yaw(R, bx[order])
    v3 = v_g[order].copy()
    v3[:, 2] = 0.0
    v_e = np.einsum("aji,aj->ai", R, v3)                                   # (A, 3), NaN kept
    # future: the next chain, valid while it lands on the k-th next keyframe
    K = cfg.fut_steps
    chain = np.full((len(order), K), -1, dtype=np.int64)
    cur = nxt[order]
    for k in range(K):
        chain[:, k] = cur
        cur = np.where(cur >= 0, nxt[np.maximum(cur, 0)], -1)
    c0 = np.maximum(chain, 0)
    on_time = (chain >= 0) & (pos[c0] == smp.nextk[p]) & (smp.nextk[p] >= 0)
    fut, fmask = _future_in_frame(trans[c0], on_time, R, et)               # (A, K, 3), (A, K)
    fx = bx[c0]                                                            # (A, K, 3) future boxes' x axes
    fyaw = np.arctan2(np.einsum("aj,akj->ak", R[:, :, 1], fx), np.einsum("aj,akj->ak", R[:, :, 0], fx))
    fyaw = np.where(fmask, fyaw, 0.0)
    in_range = agent_in_range(loc[:, 0], loc[:, 1], n_lidar[order] + n_radar[order], cfg.x_range, cfg.y_range)
    labels_by_cat = pa.array([category_to_detection_name(c) for c in cat_names], pa.string())
    cat_o = pa.array(cat[order])
    take = lambda arr, idx: arr.take(pa.array(idx))  # noqa: E731  (C-speed gathers)
    return pa.table({
        "token": take(db.token_array(T), order),
        "sample_token": take(db.token_array("sample"), srow[order]),
        "instance_token": take(db.token_array("instance"), inst[order]),
        "category": pa.array(cat_names, pa.string()).take(cat_o),
        "label": labels_by_cat.take(cat_o),
        "attributes": take(pa.array(at_str_u, pa.string()), at_idx[order]),
        "x": pa.array(loc[:, 0].astype(np.float32)),
        "y": pa.array(loc[:, 1].astype(np.float32)),
        "z": pa.array(loc[:, 2].astype(np.float32)),
        "l": pa.array(size[order, 1].astype(np.float32)),
        "w": pa.array(size[order, 0].astype(np.float32)),
        "h": pa.array(size[order, 2].astype(np.float32)),
        "yaw": pa.array(yaw.astype(np.float32)),
        "vx": pa.array(v_e[:, 0].astype(np.float32)),
        "vy": pa.array(v_e[:, 1].astype(np.float32)),
        "num_lidar_pts": pa.array(n_lidar[order].astype(np.int32)),
        "num_radar_pts": pa.array(n_radar[order].astype(np.int32)),
        "visibility": pa.array(vis_int_u[vis_idx[order]]),
        "visibility_level": take(pa.array(vis_lvl_u, pa.string()), vis_idx[order]),
        "fut_traj": _fsl(fut[..., :2].astype(np.float32), K, 2),
        "fut_yaw": _fsl(fyaw.astype(np.float32), K),
        "fut_mask": _fsl(fmask, K),
        "in_range": pa.array(in_range),
    })


def _rel_yaw(R: np.ndarray, box_x: np.ndarray) -> np.ndarray:
    """Yaw of a box (its global x axis `(N, 3)`) in the frames R `(N, 3, 3)`: atan2(ey . bx, ex . bx)."""
    ex, ey = R[:, :, 0], R[:, :, 1]
    return np.arctan2((ey * box_x).sum(-1), (ex * box_x).sum(-1))


# -- cameras --------------------------------------------------------------------------------

def _cameras_table(db, smp: _Samples, sd: _KeySD, log: _Log):
    import pyarrow as pa

    from data.geometry import invert_transform, make_transform
    from data.nuscenes import CAMERAS

    cam_idx = {c: i for i, c in enumerate(CAMERAS)}
    sel = np.asarray([c in cam_idx for c in sd.channel], dtype=bool)
    j = np.flatnonzero(sel)
    ci = np.asarray([cam_idx[sd.channel[k]] for k in j], dtype=np.int64)
    key = sd.pos[j] * len(CAMERAS) + ci
    order = np.argsort(key, kind="stable")
    j, ci, key = j[order], ci[order], key[order]
    dup = np.flatnonzero(np.diff(key) == 0)
    if len(dup):
        r = sd.rows[j[dup[0]]]
        raise db._bad("sample_data", int(r), "is_key_frame",
                      f"a second {CAMERAS[ci[dup[0]]]} keyframe for its sample ({len(dup)} like this)")
    s = len(smp.rows)
    missing = s * len(CAMERAS) - len(j)
    if missing:
        log.warn(f"{missing} camera view(s) missing: {int((np.bincount(sd.pos[j], minlength=s) < 6).sum())} "
                 "samples have fewer than 6 camera keyframes")
    rows = sd.rows[j]
    cs = sd.cs_rows[j]
    s2e_t = db.floats("calibrated_sensor", "translation", 3, rows=cs)
    s2e_q = db.quats("calibrated_sensor", "rotation", rows=cs)
    intr = db.values("calibrated_sensor", "camera_intrinsic", rows=cs)
    try:
        K = np.asarray(intr, dtype=np.float64).reshape(len(cs), 9) if len(cs) else np.zeros((0, 9))
        bad = ~np.isfinite(K).all(axis=1)
    except ValueError:
        bad = None
    if bad is None or bad.any():
        k = next(i for i, v in enumerate(intr) if np.asarray(v, dtype=object).shape != (3, 3)
                 or not np.isfinite(np.asarray(v, dtype=np.float64)).all()) if bad is None else int(np.flatnonzero(bad)[0])
        raise db._bad("calibrated_sensor", int(cs[k]), "camera_intrinsic",
                      f"expected a finite 3x3 matrix for {CAMERAS[ci[k]]}, got {intr[k]!r}")
    p = sd.pos[j]
    T_s2e = make_transform(s2e_q, s2e_t)                        # (n, 4, 4) camera -> ego(t_cam)
    T_e2g_cam = make_transform(sd.ego_q[j], sd.ego_t[j])       # ego(t_cam) -> global
    T_g2e_cur = invert_transform(make_transform(smp.ego_R[p], smp.ego_t[p]))  # global -> current ego
    cam2ego = T_g2e_cur @ T_e2g_cam @ T_s2e                     # (n, 4, 4)
    width = db.floats("sample_data", "width", rows=rows).astype(np.int32) if len(rows) else np.zeros(0, np.int32)
    height = db.floats("sample_data", "height", rows=rows).astype(np.int32) if len(rows) else np.zeros(0, np.int32)
    sdtok = db.strings("sample_data", "token")
    fname = db.values("sample_data", "filename", rows=rows)
    stok = db.strings("sample", "token")
    return pa.table({
        "sample_token": pa.array([stok[smp.rows[i]] for i in p], pa.string()),
        "channel": pa.array([CAMERAS[i] for i in ci], pa.string()),
        "sample_data_token": pa.array([sdtok[r] for r in rows], pa.string()),
        "filename": pa.array(fname, pa.string()),
        "timestamp": pa.array(db.floats("sample_data", "timestamp", rows=rows).astype(np.int64)
                              if len(rows) else np.zeros(0, np.int64)),
        "width": pa.array(width),
        "height": pa.array(height),
        "intrinsic": _fsl(K.astype(np.float32), 9),
        "sensor2ego_translation": _fsl(s2e_t.astype(np.float32), 3),
        "sensor2ego_rotation": _fsl(s2e_q.astype(np.float32), 4),
        "cam2ego": _fsl(cam2ego.reshape(-1, 16).astype(np.float32), 16),
    })


# -- lanes ----------------------------------------------------------------------------------

def _lanes_table(root: Path, samples, cfg: TablesConfig, log: _Log):
    import pyarrow as pa

    from data.nuscenes import load_map

    locs = samples.column("location").to_numpy(zero_copy_only=False)
    stoks = np.asarray(samples.column("sample_token").to_pylist(), dtype=object)
    ego_t = np.asarray(samples.column("ego_translation").combine_chunks().flatten().to_numpy()).reshape(-1, 3)
    ego_yaw = samples.column("ego_yaw").to_numpy()
    parts = []
    hashes = {}
    for loc in sorted(set(locs.tolist())):
        m = load_map(root, loc)
        hashes[m.file] = m.sha256
        rows = np.flatnonzero(locs == loc)
        parts.append(_lanes_for_map(m, stoks[rows], ego_t[rows, :2], ego_yaw[rows], cfg, log))
    schema = pa.schema([("token", pa.string()), ("sample_token", pa.string()), ("element_token", pa.string()),
                        ("kind", pa.string()), ("points", pa.list_(pa.list_(pa.float32(), 2)))])
    if not parts:
        return schema.empty_table(), hashes
    return pa.concat_tables([p.cast(schema) for p in parts]), hashes


def map_elements(m, cfg: TablesConfig | None = None):
    """A map's lane elements as global LineStrings -> (geoms, kinds, element tokens, group ids).

    Boundary rings (union of road_segment and lane polygons) are cut into pieces of
    `cfg.boundary_chunk` vertices so that clipping touches only the nearby part of a long
    ring; the pieces of one ring share a group id and are merged again after clipping.
    """
    import shapely

    cfg = cfg or TablesConfig()
    geoms, kinds, toks, groups = [], [], [], []

    def add(g, kind, tok, grp):
        geoms.append(g)
        kinds.append(kind)
        toks.append(tok)
        groups.append(grp)

    gid = 0
    for layer in ("road_divider", "lane_divider"):
        for tok, xy in m.lines(layer):
            if len(xy) >= 2:
                add(shapely.linestrings(xy), layer, tok, gid)
                gid += 1
    for tok, ext, _ in m.polygons("ped_crossing"):
        if len(ext) >= 3:
            ring = np.vstack([ext, ext[:1]]) if not np.array_equal(ext[0], ext[-1]) else ext
            add(shapely.linestrings(ring), "ped_crossing", tok, gid)
            gid += 1
    polys = []
    for layer in ("road_segment", "lane"):
        for _, ext, holes in m.polygons(layer):
            if len(ext) >= 3:
                polys.append(shapely.polygons(ext, holes=[h for h in holes if len(h) >= 3] or None))
    if polys:
        arr = np.asarray(polys, dtype=object)
        bad = ~shapely.is_valid(arr)
        if bad.any():
            arr[bad] = shapely.make_valid(arr[bad])
        union = shapely.union_all(arr)
        rings = []
        for poly in shapely.get_parts(union):
            if shapely.get_type_id(poly) != 3:  # only polygons carry boundary rings
                continue
            rings.append(shapely.get_exterior_ring(poly))
            rings += list(shapely.get_interior_ring(poly, i) for i in range(shapely.get_num_interior_rings(poly)))
        step = max(2, int(cfg.boundary_chunk))
        for n, ring in enumerate(rings):
            xy = shapely.get_coordinates(ring)
            for a in range(0, len(xy) - 1, step - 1):
                seg = xy[a:a + step]
                if len(seg) >= 2:
                    add(shapely.linestrings(seg), "boundary", f"boundary-{n}", gid)
            gid += 1
    return (np.asarray(geoms, dtype=object), np.asarray(kinds, dtype=object),
            np.asarray(toks, dtype=object), np.asarray(groups, dtype=np.int64))


def _lanes_for_map(m, stoks: np.ndarray, ego_xy: np.ndarray, ego_yaw: np.ndarray, cfg: TablesConfig, log: _Log):
    """Clip every element near each sample to the sample's range box, vectorised over all pairs."""
    import pyarrow as pa
    import shapely

    geoms, kinds, toks, groups = map_elements(m, cfg)
    s = len(stoks)
    empty = pa.table({"token": pa.array([], pa.string()), "sample_token": pa.array([], pa.string()),
                      "element_token": pa.array([], pa.string()), "kind": pa.array([], pa.string()),
                      "points": pa.array([], pa.list_(pa.list_(pa.float32(), 2)))})
    if not len(geoms) or not s:
        return empty
    x0, x1 = cfg.x_range
    y0, y1 = cfg.y_range
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])       # (5, 2) ego frame
    c, sn = np.cos(ego_yaw), np.sin(ego_yaw)
    gx = ego_xy[:, None, 0] + c[:, None] * corners[:, 0] - sn[:, None] * corners[:, 1]  # (S, 5)
    gy = ego_xy[:, None, 1] + sn[:, None] * corners[:, 0] + c[:, None] * corners[:, 1]
    boxes = shapely.polygons(np.stack([gx, gy], axis=-1))                          # (S,)
    tree = shapely.STRtree(geoms)
    bi, gi = tree.query(boxes, predicate="intersects")                             # pairs
    if not len(bi):
        return empty
    shapely.prepare(boxes)
    inside = shapely.contains_properly(boxes[bi], geoms[gi])                       # (P,) no clipping needed
    clipped = geoms[gi].copy()                                                     # (P,)
    cut = ~inside
    clipped[cut] = shapely.intersection(geoms[gi[cut]], boxes[bi[cut]])
    # merge the clipped parts of each (sample, group): boundary pieces and crossing outlines
    part, pidx = shapely.get_parts(clipped, return_index=True)
    is_line = shapely.get_type_id(part) == 1
    part, pidx = part[is_line], pidx[is_line]
    key = bi[pidx] * (int(groups.max()) + 1) + groups[gi[pidx]]
    uk, inv = np.unique(key, return_inverse=True)
    srt = np.argsort(inv, kind="stable")
    part, pidx, inv = part[srt], pidx[srt], inv[srt]
    n_parts = np.bincount(inv, minlength=len(uk))
    merged = np.empty(len(uk), dtype=object)
    single = n_parts[inv] == 1
    merged[inv[single]] = part[single]
    multi_g = np.flatnonzero(n_parts > 1)
    if len(multi_g):  # groups clipped into several parts: join the parts that touch
        sel = ~single
        _, local_idx = np.unique(inv[sel], return_inverse=True)
        merged[multi_g] = shapely.line_merge(shapely.multilinestrings(part[sel], indices=local_idx), directed=True)
    piece, midx = shapely.get_parts(merged, return_index=True)
    is_line = (shapely.get_type_id(piece) == 1) & (shapely.length(piece) > 1e-6)
    piece, midx = piece[is_line], midx[is_line]
    # representative pair of each group -> sample, element token, kind
    first_pair = np.zeros(len(uk), dtype=np.int64)
    first_pair[inv] = pidx
    b_of = bi[first_pair][midx]
    g_of = gi[first_pair][midx]
    # piece number within its group
    grp = midx
    starts = np.r_[0, np.flatnonzero(np.diff(grp)) + 1]
    nth = np.arange(len(grp)) - np.repeat(starts, np.diff(np.r_[starts, len(grp)]))
    coords, cidx = shapely.get_coordinates(piece, return_index=True)             # (M, 2)
    bb = b_of[cidx]
    dx, dy = coords[:, 0] - ego_xy[bb, 0], coords[:, 1] - ego_xy[bb, 1]
    cc, ss = c[bb], sn[bb]
    local = np.stack([cc * dx + ss * dy, -ss * dx + cc * dy], axis=1).astype(np.float32)
    local[:, 0] = np.clip(local[:, 0], x0, x1)  # remove 1e-12 overshoot from the rotation
    local[:, 1] = np.clip(local[:, 1], y0, y1)
    offsets = np.r_[0, np.cumsum(np.bincount(cidx, minlength=len(piece)))].astype(np.int32)
    pts = pa.ListArray.from_arrays(pa.array(offsets), _fsl(local, 2))
    etok = [t if k == 0 else f"{t}#{k}" for t, k in zip(toks[g_of].tolist(), nth.tolist())]
    st = stoks[b_of].tolist()
    return pa.table({
        "token": pa.array([f"{a}/{b}" for a, b in zip(st, etok)], pa.string()),
        "sample_token": pa.array(st, pa.string()),
        "element_token": pa.array(etok, pa.string()),
        "kind": pa.array(kinds[g_of].tolist(), pa.string()),
        "points": pts,
    })
