"""Reader of a nuScenes-format dataroot: the 13 JSON tables of `DATAROOT/<version>/` and the
map expansion `DATAROOT/maps/expansion/<location>.json`.

The same code path serves the real nuScenes dataset and our synthetic one. Tables are
loaded with orjson (the sha256 of every file is computed from the bytes actually read, in
a helper thread: hashlib releases the GIL), indexed by token on demand, and converted to
columnar numpy arrays by the validating accessors below. Every problem with the input is
a one-line `VLPError` naming the file, table, token and field, e.g.

    v1.0-synth/sample_annotation.json: token 'a1' field 'sample_token': sample 'zz' does not exist (3 records like this)

Nothing here writes files.
"""
from __future__ import annotations

import hashlib
import itertools
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from vlp.core.errors import VLPError
from vlp.core.log import progress as progress_bar

# The 13 tables of a nuScenes release (docs/schema_nuscenes.md).
TABLES: tuple[str, ...] = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
    "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)

# location -> city. Boston drives on the right, Singapore on the left.
LOCATIONS: dict[str, str] = {
    "boston-seaport": "boston",
    "singapore-onenorth": "singapore",
    "singapore-hollandvillage": "singapore",
    "singapore-queenstown": "singapore",
}

CAMERAS: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)
LIDAR = "LIDAR_TOP"
ROUTE_COMMANDS_FILE = "vlp_route_commands.json"  # the synthetic generator's route commands (data/synth.py)
STOP_POINTS_FILE = "vlp_stop_points.json"  # the synthetic generator's ego stop points (data/synth.py), a training-only target

QUAT_TOL = 1e-3  # |norm(q) - 1| above this is a non-unit quaternion (an error)
# Global x, y of a pose or box: nuScenes' largest map (boston-seaport) spans about 3 km, so a coordinate
# beyond 100 km is not a place but a damaged value (it would also lose its metres in float32).
COORD_LIMIT_M = 1e5


def _loads(data: bytes) -> Any:
    """orjson (fast); on failure the standard library parser, which also accepts the NaN /
    Infinity literals Python writes, so such values are reported as bad box values by the
    validators rather than as malformed JSON. Its error (with line and column) is the one raised."""
    import json

    try:
        import orjson
    except ImportError:  # pragma: no cover - orjson is a declared dependency
        return json.loads(data)
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


def read_json(path: Path, what: str, *, rel_to: Path | None = None) -> tuple[Any, str]:
    """Load a JSON file -> (object, sha256 hex of its bytes). VLPError when missing or malformed.

    `what` names the table for the message ("table 'sample'", "map expansion of boston-seaport").
    """
    name = str(path.relative_to(rel_to)) if rel_to is not None else str(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise VLPError(f"{path}: missing ({what}); is the dataroot complete?") from None
    except OSError as e:
        raise VLPError(f"{path}: cannot read ({what}): {e.strerror}") from None
    digest: dict[str, str] = {}

    def _hash() -> None:
        digest["h"] = hashlib.sha256(data).hexdigest()

    th = threading.Thread(target=_hash) if len(data) > (8 << 20) else None
    if th is not None:
        th.start()
    else:
        _hash()
    try:
        obj = _loads(data)
    except ValueError as e:  # orjson.JSONDecodeError and json.JSONDecodeError are ValueErrors
        line = getattr(e, "lineno", None)
        col = getattr(e, "colno", None)
        where = f" at line {line} column {col}" if line is not None else ""
        msg = getattr(e, "msg", str(e))
        raise VLPError(f"{name}: malformed JSON{where} ({what}): {msg}") from None
    finally:
        if th is not None:
            th.join()
    return obj, digest["h"]


def find_versions(dataroot: str | os.PathLike) -> list[str]:
    """Version folders of a dataroot: sub-folders holding a `scene.json`."""
    root = Path(dataroot)
    if not root.is_dir():
        raise VLPError(f"{root}: dataroot is not a directory")
    return sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "scene.json").is_file())


def resolve_version(dataroot: str | os.PathLike, version: str | None) -> str:
    """The version to read: `version`, or the single version the dataroot holds."""
    root = Path(dataroot)
    if version:
        if not (root / version).is_dir():
            have = find_versions(root) if root.is_dir() else []
            raise VLPError(f"{root / version}: version folder missing (dataroot holds: {', '.join(have) or 'none'})")
        return version
    have = find_versions(root)
    if len(have) == 1:
        return have[0]
    if not have:
        raise VLPError(f"{root}: no version folder with scene.json found (expected DATAROOT/<version>/scene.json)")
    raise VLPError(f"{root}: holds several versions ({', '.join(have)}); pass --version")


def input_files(dataroot: str | os.PathLike, version: str) -> list[Path]:
    """Every input file the derived tables depend on (for the fingerprint)."""
    root = Path(dataroot)
    files = [root / version / f"{t}.json" for t in TABLES]
    for name in ("vlp_splits.json", ROUTE_COMMANDS_FILE, STOP_POINTS_FILE):
        extra = root / version / name
        if extra.is_file():
            files.append(extra)
    exp = root / "maps" / "expansion"
    if exp.is_dir():
        files += sorted(exp.glob("*.json"))
    return files


@dataclass
class NuScenesData:
    """The 13 tables of one version, as lists of records, plus token indexes built on demand."""

    dataroot: Path
    version: str
    records: dict[str, list[dict]]
    hashes: dict[str, str] = field(default_factory=dict)  # relative path -> sha256
    _index: dict[str, dict[str, int]] = field(default_factory=dict, repr=False)
    _tokens: dict[str, Any] = field(default_factory=dict, repr=False)

    def file(self, table: str) -> str:
        return f"{self.version}/{table}.json"

    def index(self, table: str) -> dict[str, int]:
        """token -> row of `table` (built once)."""
        if table not in self._index:
            recs = self.records[table]
            toks = self.strings(table, "token")
            idx = {t: i for i, t in enumerate(toks)}
            if len(idx) != len(recs):
                seen: set[str] = set()
                dup = next(t for t in toks if t in seen or seen.add(t))
                raise VLPError(f"{self.file(table)}: token {dup!r} field 'token': duplicate token in table {table!r}")
            self._index[table] = idx
        return self._index[table]

    def get(self, table: str, token: str) -> dict:
        try:
            return self.records[table][self.index(table)[token]]
        except KeyError:
            raise VLPError(f"{self.file(table)}: token {token!r}: no such record in table {table!r}") from None

    def token_array(self, table: str):
        """The table's tokens as a pyarrow string array (checked for duplicates once)."""
        import pyarrow as pa

        key = ("pa", table)
        if key not in self._tokens:
            toks = self.strings(table, "token")
            if len(set(toks)) != len(toks):  # Python caches str hashes: ~10x cheaper than pc.count_distinct
                self.index(table)  # raises naming the duplicate
            self._tokens[key] = pa.array(toks, type=pa.string())
        return self._tokens[key]

    def release(self, table: str) -> None:
        """Drop a table's records once its columns are extracted (its token array stays available)."""
        self.token_array(table)
        self.records[table] = []
        self._tokens.pop(table, None)
        self._index.pop(table, None)

    # -- validating columnar accessors ------------------------------------------------
    def bad_field(self, table: str, i: int, fld: str, problem: str, count: int = 1) -> VLPError:
        rec = self.records[table][i]
        tok = rec.get("token", f"#{i}") if isinstance(rec, dict) else f"#{i}"
        more = f" ({count} records like this)" if count > 1 else ""
        return VLPError(f"{self.file(table)}: token {tok!r} field {fld!r}: {problem}{more}")

    def values(self, table: str, fld: str, rows: np.ndarray | None = None) -> list:
        recs = self.records[table]
        it = recs if rows is None else [recs[i] for i in rows]
        try:
            return [r[fld] for r in it]
        except (KeyError, TypeError):
            for j, r in enumerate(it):
                if not isinstance(r, dict) or fld not in r:
                    i = j if rows is None else int(rows[j])
                    if not isinstance(r, dict):
                        raise VLPError(f"{self.file(table)}: record #{i} is not a JSON object") from None
                    raise self.bad_field(table, i, fld, "missing field") from None
            raise

    def strings(self, table: str, fld: str) -> list[str]:
        if fld == "token" and table in self._tokens:
            return self._tokens[table]
        vals = self.values(table, fld)
        bad = [i for i, v in enumerate(vals) if not isinstance(v, str)] if not _all_str(vals) else []
        if bad:
            raise self.bad_field(table, bad[0], fld, f"expected a string, got {vals[bad[0]]!r}", len(bad))
        if fld == "token":
            self._tokens[table] = vals
        return vals

    def floats(self, table: str, fld: str, width: int | None = None, rows: np.ndarray | None = None,
               finite: bool = True) -> np.ndarray:
        """Numeric field -> float64 array `(N,)` or `(N, width)`; errors name the first bad record."""
        vals = self.values(table, fld, rows)
        if not vals:
            return np.zeros((0,) if width is None else (0, width), dtype=np.float64)
        try:
            if width is None:
                arr = np.asarray(vals, dtype=np.float64)
            elif _all_lists(vals) and set(map(len, vals)) == {width}:  # then a flat iterator is exact (and 3x faster)
                arr = np.fromiter(itertools.chain.from_iterable(vals), dtype=np.float64,
                                  count=len(vals) * width).reshape(len(vals), width)
            else:
                arr = np.zeros(0)
            ok_shape = arr.shape == ((len(vals),) if width is None else (len(vals), width))
        except (ValueError, TypeError):
            ok_shape = False
        if not ok_shape:
            for j, v in enumerate(vals):
                try:
                    a = np.asarray(v, dtype=np.float64)
                    if a.shape == (() if width is None else (width,)) and not isinstance(v, (str, bytes)) and \
                            (width is None or all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                        continue
                except (ValueError, TypeError):
                    pass
                i = j if rows is None else int(rows[j])
                want = "a number" if width is None else f"a list of {width} numbers"
                raise self.bad_field(table, i, fld, f"expected {want}, got {v!r}")
            raise self.bad_field(table, 0, fld, "inconsistent values")  # pragma: no cover
        if finite:
            badm = ~np.isfinite(arr) if width is None else ~np.isfinite(arr).all(axis=1)
            if badm.any():
                j = int(np.flatnonzero(badm)[0])
                i = j if rows is None else int(rows[j])
                raise self.bad_field(table, i, fld, f"non-finite value {vals[j]!r} (NaN or infinity)", int(badm.sum()))
        return arr

    def quats(self, table: str, fld: str = "rotation", rows: np.ndarray | None = None) -> np.ndarray:
        """Quaternion field (w, x, y, z) -> `(N, 4)` float64, normalised; a non-unit one is an error."""
        q = self.floats(table, fld, 4, rows)
        n = np.linalg.norm(q, axis=1)
        badm = np.abs(n - 1.0) > QUAT_TOL
        if badm.any():
            j = int(np.flatnonzero(badm)[0])
            i = j if rows is None else int(rows[j])
            raise self.bad_field(table, i, fld, f"non-unit quaternion (norm {n[j]:.6g}); expected (w, x, y, z) with norm 1",
                            int(badm.sum()))
        return q / n[:, None]

    def refs(self, table: str, fld: str | list[str], target: str, allow_empty: bool = False,
             rows: np.ndarray | None = None, values: list | None = None) -> np.ndarray:
        """Token field referring to `target` -> int64 rows of `target` (-1 for '' when allowed).

        A token that does not exist in `target` is an error naming the first such record and the count.
        With a list of fields the lookups share one pass and the result is their concatenation.
        """
        import pyarrow as pa
        import pyarrow.compute as pc

        if isinstance(fld, (list, tuple)):  # several fields in one lookup pass: rows are concatenated
            fields = list(fld)
            vals = [v for f in fields for v in self.values(table, f, rows)]
        else:
            fields = [fld]
            vals = values if values is not None else self.values(table, fld, rows)
        m = max(1, len(vals) // len(fields))

        def where(j: int) -> tuple[int, str]:
            k, r = divmod(j, m)
            return (r if rows is None else int(rows[r])), fields[min(k, len(fields) - 1)]

        if not _all_str(vals):
            j = next(k for k, v in enumerate(vals) if not isinstance(v, str))
            i, f = where(j)
            raise self.bad_field(table, i, f, f"expected a token string, got {vals[j]!r}")
        arr = pa.array(vals, type=pa.string())
        keys = self.token_array(target)
        idx = pc.index_in(arr, value_set=keys).to_numpy(zero_copy_only=False)
        idx = np.where(np.isnan(idx), -1, idx).astype(np.int64) if idx.dtype.kind == "f" else idx.astype(np.int64)
        missing = idx < 0
        if allow_empty:
            empty = np.asarray(pc.equal(arr, "").to_numpy(zero_copy_only=False), dtype=bool)
            missing &= ~empty
        if missing.any():
            j = int(np.flatnonzero(missing)[0])
            i, f = where(j)
            raise self.bad_field(table, i, f, f"{target} {vals[j]!r} does not exist", int(missing.sum()))
        return idx


def _all_lists(vals: list) -> bool:
    """Every value a list of numbers (a string "123" would pass a length test and parse digit by digit)."""
    return set(map(type, vals)) <= {list, tuple} and set(map(type, itertools.chain.from_iterable(vals))) <= {int, float}


def check_coordinates(db: "NuScenesData", table: str, fld: str, xyz: np.ndarray, rows: np.ndarray | None = None) -> None:
    """A global x or y beyond COORD_LIMIT_M is an error naming the first record and the count."""
    bad = (np.abs(xyz[:, :2]) > COORD_LIMIT_M).any(axis=1)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        i = j if rows is None else int(rows[j])
        raise db.bad_field(table, i, fld, f"coordinate {xyz[j, :2].tolist()} m is beyond {COORD_LIMIT_M:.0e} m of the map "
                      "origin (nuScenes' maps span about 3 km)", int(bad.sum()))


def _all_str(vals: list) -> bool:
    return not vals or set(map(type, vals)) == {str}


def require_tables(dataroot: str | os.PathLike, version: str, tables: Iterable[str] = TABLES) -> None:
    """VLPError naming the first missing table file of `DATAROOT/<version>/`."""
    vdir = Path(dataroot) / version
    missing = [t for t in tables if not (vdir / f"{t}.json").is_file()]
    if missing:
        raise VLPError(f"{vdir / (missing[0] + '.json')}: missing table {missing[0]!r}"
                       + (f" (also missing: {', '.join(missing[1:])})" if len(missing) > 1 else "")
                       + "; a nuScenes version folder holds all 13 tables")


def load(dataroot: str | os.PathLike, version: str | None = None, progress: bool = True,
         tables: Iterable[str] = TABLES, keyframes_only: bool = False) -> NuScenesData:
    """Load the tables of `DATAROOT/<version>/` (each must be a JSON list of objects).

    `keyframes_only`: keep only keyframe sample_data (`is_key_frame`), the LIDAR_TOP sweeps
    (non-keyframe LIDAR_TOP sample_data, 20 Hz on real nuScenes: the derived tables take the
    past-only ego status from their ego poses) and the ego poses they use, dropping the other
    sweeps right after parsing. On real trainval (2.6M sample_data and ego_pose records, ~93%
    sweeps, ~13% of them LIDAR_TOP) this bounds memory. The LIDAR_TOP sweeps are found through
    calibrated_sensor -> sensor, so both are parsed first when they are loaded; without them
    every sweep is dropped.
    """
    root = Path(dataroot)
    version = resolve_version(root, version)
    vdir = root / version
    tables = list(tables)
    require_tables(root, version, tables)
    records: dict[str, list[dict]] = {}
    hashes: dict[str, str] = {}
    if keyframes_only and "sample_data" in tables and "ego_pose" in tables:
        for t in ("sample_data", "sensor", "calibrated_sensor"):  # the sensors, then sample_data, then ego_pose
            if t in tables:
                tables.remove(t)
                tables.insert(0, t)
    bar = progress_bar(tables, desc="read tables", unit="table", disable=not progress, leave=False)
    for t in bar:
        bar.set_postfix_str(t)
        obj, h = read_json(vdir / f"{t}.json", f"table {t!r}", rel_to=root)
        if not isinstance(obj, list):
            raise VLPError(f"{version}/{t}.json: table {t!r} must be a JSON list of records, got {type(obj).__name__}")
        if keyframes_only and t == "sample_data" and "ego_pose" in tables:
            sweep_cs = _lidar_calibrations(records)
            try:
                obj = [r for r in obj if r["is_key_frame"] or r.get("calibrated_sensor_token") in sweep_cs]
                used = {r["ego_pose_token"] for r in obj}
            except (KeyError, TypeError):
                bad = next(i for i, r in enumerate(obj) if not isinstance(r, dict) or "is_key_frame" not in r
                           or "ego_pose_token" not in r)
                f = "is_key_frame" if isinstance(obj[bad], dict) and "is_key_frame" not in obj[bad] else "ego_pose_token"
                raise VLPError(f"{version}/sample_data.json: token {_tok(obj[bad], bad)!r} field {f!r}: "
                               "missing field") from None
        if keyframes_only and t == "ego_pose" and "sample_data" in records:
            try:
                obj = [r for r in obj if r["token"] in used]
            except (KeyError, TypeError):
                bad = next(i for i, r in enumerate(obj) if not isinstance(r, dict) or "token" not in r)
                raise VLPError(f"{version}/ego_pose.json: record #{bad} field 'token': missing field") from None
        records[t] = obj
        hashes[f"{version}/{t}.json"] = h
    return NuScenesData(dataroot=root, version=version, records={t: records[t] for t in sorted(records)},
                        hashes=hashes)


def _lidar_calibrations(records: dict[str, list[dict]]) -> set:
    """Tokens of the LIDAR_TOP calibrated_sensor records among the tables parsed so far (empty
    when calibrated_sensor or sensor is missing; a malformed record is reported later, by the
    validating accessors)."""
    lidar = {s.get("token") for s in records.get("sensor", []) if isinstance(s, dict) and s.get("channel") == LIDAR}
    return {c.get("token") for c in records.get("calibrated_sensor", [])
            if isinstance(c, dict) and c.get("sensor_token") in lidar}


def _tok(rec: Any, i: int) -> str:
    return rec.get("token", f"#{i}") if isinstance(rec, dict) else f"#{i}"


# -- map expansion ------------------------------------------------------------------------

@dataclass
class MapData:
    """One map expansion file: node coordinates and the layers the tables use."""

    location: str
    file: str
    sha256: str
    layers: dict[str, list[dict]]
    _node_index: dict[str, int] | None = None
    _node_xy: np.ndarray | None = None

    def bad_field(self, layer: str, tok: str, fld: str, problem: str) -> VLPError:
        return VLPError(f"{self.file}: layer {layer!r} token {tok!r} field {fld!r}: {problem}")

    def node_xy(self) -> tuple[dict[str, int], np.ndarray]:
        if self._node_xy is None:
            nodes = self.layers.get("node", [])
            try:
                toks = [n["token"] for n in nodes]
                xy = np.asarray([(n["x"], n["y"]) for n in nodes], dtype=np.float64).reshape(-1, 2)
            except (KeyError, TypeError, ValueError):
                for n in nodes:
                    for f in ("token", "x", "y"):
                        if not isinstance(n, dict) or f not in n:
                            raise self.bad_field("node", str(n.get("token", "?")) if isinstance(n, dict) else "?",
                                            f, "missing field") from None
                        if f != "token" and not isinstance(n[f], (int, float)):
                            raise self.bad_field("node", n["token"], f, f"expected a number, got {n[f]!r}") from None
                raise
            badm = ~np.isfinite(xy).all(axis=1)
            if badm.any():
                j = int(np.flatnonzero(badm)[0])
                raise self.bad_field("node", toks[j], "x", f"non-finite coordinate ({int(badm.sum())} nodes like this)")
            self._node_index = {t: i for i, t in enumerate(toks)}
            self._node_xy = xy
        return self._node_index, self._node_xy

    def _coords(self, layer: str, tok: str, fld: str, node_tokens: list) -> np.ndarray:
        idx, xy = self.node_xy()
        try:
            rows = [idx[n] for n in node_tokens]
        except KeyError as e:
            raise self.bad_field(layer, tok, fld, f"node {e.args[0]!r} does not exist") from None
        except TypeError:
            raise self.bad_field(layer, tok, fld, "expected a list of node tokens") from None
        return xy[rows]

    def _get(self, layer: str) -> list[dict]:
        recs = self.layers.get(layer, [])
        if not isinstance(recs, list):
            raise VLPError(f"{self.file}: layer {layer!r} must be a list of records")
        return recs

    def lines(self, layer: str) -> list[tuple[str, np.ndarray]]:
        """Line layer (road_divider, lane_divider) -> [(element token, (K, 2) global xy)]."""
        lines = {r.get("token"): r for r in self._get("line")}
        out = []
        for r in self._get(layer):
            tok = r.get("token", "?")
            lt = r.get("line_token")
            if lt not in lines:
                raise self.bad_field(layer, tok, "line_token", f"line {lt!r} does not exist")
            out.append((tok, self._coords("line", lt, "node_tokens", lines[lt].get("node_tokens"))))
        return out

    def polygons(self, layer: str) -> list[tuple[str, np.ndarray, list[np.ndarray]]]:
        """Polygon layer (ped_crossing, road_segment, lane, ...) -> [(token, exterior (K, 2), holes)]."""
        polys = {r.get("token"): r for r in self._get("polygon")}
        out = []
        for r in self._get(layer):
            tok = r.get("token", "?")
            pt = r.get("polygon_token")
            if pt not in polys:
                raise self.bad_field(layer, tok, "polygon_token", f"polygon {pt!r} does not exist")
            p = polys[pt]
            ext = self._coords("polygon", pt, "exterior_node_tokens", p.get("exterior_node_tokens"))
            holes = [self._coords("polygon", pt, "holes", h.get("node_tokens") if isinstance(h, dict) else h)
                     for h in p.get("holes", [])]
            out.append((tok, ext, holes))
        return out


def load_map(dataroot: str | os.PathLike, location: str) -> MapData:
    """`DATAROOT/maps/expansion/<location>.json` -> MapData."""
    root = Path(dataroot)
    path = root / "maps" / "expansion" / f"{location}.json"
    rel = f"maps/expansion/{location}.json"
    if not path.is_file():
        raise VLPError(f"{path}: map expansion of location {location!r} is missing "
                       "(needed for the lanes table; install the nuScenes map expansion v1.3)")
    obj, h = read_json(path, f"map expansion of {location}", rel_to=root)
    if not isinstance(obj, dict):
        raise VLPError(f"{rel}: map expansion must be a JSON object of layers")
    return MapData(location=location, file=rel, sha256=h, layers=obj)
