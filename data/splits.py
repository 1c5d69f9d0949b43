"""Named scene splits and split specs.

A named split is a list of scene names. Sources, in order:
  1. `DATAROOT/<version>/vlp_splits.json` (written by the synthetic generator):
     `{"train": [scene names], "val": [...]}`;
  2. the official nuScenes lists shipped in `data/nuscenes_splits.json`
     (`{"train": [...], "val": [...], "test": [...], "mini_train": [...], ...}`).

A spec is terms joined by `&` (intersection): a split name, `city:boston` /
`city:singapore`, `location:<name>`, or `all`; e.g. `train&city:boston`.
`resolve_split(spec, scenes)` -> the set of scene names. An unknown name or a spec
that selects no scene is a `VLPError`.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable

from vlp.core.errors import VLPError

OFFICIAL_SPLITS = Path(__file__).with_name("nuscenes_splits.json")
SPLITS_META_KEY = b"vlp_splits"          # samples.parquet schema metadata: JSON {name: [scenes]}
SPLITS_SOURCE_META_KEY = b"vlp_splits_source"


def _validate_lists(obj: Any, path: str) -> dict[str, list[str]]:
    if isinstance(obj, dict) and "splits" in obj and isinstance(obj["splits"], dict):
        obj = obj["splits"]
    if not isinstance(obj, dict):
        raise VLPError(f"{path}: split file must be a JSON object {{split name: [scene names]}}")
    out: dict[str, list[str]] = {}
    for name, scenes in obj.items():
        if str(name).startswith("_"):  # metadata such as "_source"
            continue
        if not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes):
            raise VLPError(f"{path}: split {name!r} must be a list of scene-name strings")
        out[str(name)] = scenes
    return out


# splits that must not share a scene (a scene in train and val would evaluate on what was trained on)
DISJOINT = (("train", "val"), ("train", "test"), ("val", "test"), ("mini_train", "mini_val"))


def check_split_lists(lists: dict[str, list[str]], source: str, scene_names=None) -> None:
    """VLPError naming the file, split and scene when two splits of DISJOINT share a scene, or, given the
    dataset's `scene_names` (for the dataset's own vlp_splits.json, which lists only its scenes), a split
    names a scene the dataset does not have. The official lists name all 1000 scenes and are not held
    to a partial dataroot's."""
    for a, b in DISJOINT:
        if a in lists and b in lists:
            both = [x for x in lists[a] if x in set(lists[b])]
            if both:
                raise VLPError(f"{source}: splits {a!r} and {b!r} share scene {both[0]!r}"
                               + (f" ({len(both)} scenes like this)" if len(both) > 1 else "")
                               + "; a scene belongs to one of them")
    if scene_names is not None:
        have = set(scene_names)
        for name, scenes in lists.items():
            gone = [x for x in scenes if x not in have]
            if gone:
                raise VLPError(f"{source}: split {name!r} names scene {gone[0]!r}, which scene.json does not have"
                               + (f" ({len(gone)} scenes like this)" if len(gone) > 1 else ""))


def load_split_lists(dataroot: str | os.PathLike, version: str) -> tuple[dict[str, list[str]], str]:
    """-> ({split name: [scene names]}, source path). VLPError when no split file exists."""
    from data.nuscenes import read_json

    own = Path(dataroot) / version / "vlp_splits.json"
    for path in (own, OFFICIAL_SPLITS):
        if path.is_file():
            obj, _ = read_json(path, "split lists")
            return _validate_lists(obj, str(path)), str(path)
    raise VLPError(f"no split lists: neither {own} nor {OFFICIAL_SPLITS} exists "
                   "(the official nuScenes lists belong in data/nuscenes_splits.json)")


def split_preference(version: str, names: Iterable[str]) -> list[str]:
    """Order in which split names claim a scene for the samples table's `split` column."""
    names = list(names)
    first = ["mini_train", "mini_val"] if "mini" in version else []
    first += ["train", "val", "test"]
    return [n for n in first if n in names] + sorted(n for n in names if n not in first)


def scene_split_names(scene_names: Iterable[str], lists: dict[str, list[str]], version: str) -> list[str]:
    """Per scene, the first split (by `split_preference`) that lists it, else ''."""
    owner: dict[str, str] = {}
    for name in reversed(split_preference(version, lists)):
        for s in lists[name]:
            owner[s] = name
    return [owner.get(s, "") for s in scene_names]


def _scene_rows(scenes: Any) -> tuple[dict[str, tuple[str, str, str]], dict[str, list[str]] | None]:
    """-> ({scene name: (location, city, split)}, split lists from table metadata or None)."""
    from data.nuscenes import LOCATIONS

    meta_lists = None
    rows: dict[str, tuple[str, str, str]] = {}
    if hasattr(scenes, "schema") and hasattr(scenes, "column_names"):  # a pyarrow Table
        import json

        cols = scenes.column_names
        if "scene_name" not in cols or "location" not in cols:
            raise VLPError("resolve_split: the table needs columns scene_name and location (the samples table)")
        md = scenes.schema.metadata or {}
        if SPLITS_META_KEY in md:
            meta_lists = json.loads(md[SPLITS_META_KEY])
        names = scenes.column("scene_name").to_pylist()
        locs = scenes.column("location").to_pylist()
        cities = scenes.column("city").to_pylist() if "city" in cols else [LOCATIONS.get(l, "") for l in locs]
        splits = scenes.column("split").to_pylist() if "split" in cols else [""] * len(names)
        for n, l, c, s in zip(names, locs, cities, splits):
            rows.setdefault(n, (l, c, s or ""))
        return rows, meta_lists
    for r in scenes:
        if not isinstance(r, dict):
            raise VLPError("resolve_split: scenes must be a samples table or records with name and location")
        n = r.get("scene_name", r.get("name"))
        l = r.get("location", "")
        if n is None:
            raise VLPError(f"resolve_split: scene record without a name: {r!r}")
        rows.setdefault(n, (l, r.get("city") or LOCATIONS.get(l, ""), r.get("split", "") or ""))
    return rows, None


def resolve_split(spec: str, scenes: Any, splits: dict[str, list[str]] | None = None) -> set[str]:
    """Scene names selected by `spec` among `scenes` (a samples table or scene records).

    `splits` gives the named split lists; by default those stored in the samples table's
    metadata at build time, else the table's `split` column.
    """
    rows, meta_lists = _scene_rows(scenes)
    lists = splits if splits is not None else meta_lists
    if lists is None:
        by_col: dict[str, list[str]] = {}
        for n, (_, _, s) in rows.items():
            if s:
                by_col.setdefault(s, []).append(n)
        lists = by_col
    if not isinstance(spec, str) or not spec.strip():
        raise VLPError(f"empty split spec {spec!r}; use e.g. train, val, city:boston, train&city:boston, all")
    every = set(rows)
    result = set(every)
    for term in (t.strip() for t in spec.split("&")):
        if not term:
            raise VLPError(f"split spec {spec!r}: empty term around '&'")
        if term == "all":
            sel = every
        elif term.startswith("city:"):
            city = term[5:]
            known = sorted({c for _, c, _ in rows.values() if c} | {"boston", "singapore"})
            if city not in known:
                raise VLPError(f"split spec {spec!r}: unknown city {city!r} (known: {', '.join(known)})")
            sel = {n for n, (_, c, _) in rows.items() if c == city}
        elif term.startswith("location:"):
            from data.nuscenes import LOCATIONS

            loc = term[9:]
            known = sorted({l for l, _, _ in rows.values() if l} | set(LOCATIONS))
            if loc not in known:
                raise VLPError(f"split spec {spec!r}: unknown location {loc!r} (known: {', '.join(known)})")
            sel = {n for n, (l, _, _) in rows.items() if l == loc}
        else:
            if term not in lists:
                have = ", ".join(sorted(lists)) or "none: no split lists (vlp_splits.json or data/nuscenes_splits.json)"
                raise VLPError(f"split spec {spec!r}: unknown split {term!r} (splits: {have}; "
                               "also all, city:<name>, location:<name>)")
            sel = set(lists[term]) & every
        result &= sel
    if not result:
        raise VLPError(f"split spec {spec!r} selects no scene (of {len(every)} scenes)")
    return result
