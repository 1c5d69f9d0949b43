"""Split specs: named splits, cities, locations, `all`, intersections, and their errors."""
from __future__ import annotations

import json

import pytest

import data.splits as splits_mod
from vlp.core.errors import VLPError
from data.splits import load_split_lists, resolve_split, scene_split_names
from data.tables import build_tables, load_table
from nusc_fixture import NuscFixture

SCENES = [
    {"name": "scene-b1", "location": "boston-seaport"},
    {"name": "scene-b2", "location": "boston-seaport"},
    {"name": "scene-s1", "location": "singapore-onenorth"},
    {"name": "scene-s2", "location": "singapore-queenstown"},
]
LISTS = {"train": ["scene-b1", "scene-s1", "scene-x"], "val": ["scene-b2", "scene-s2"]}


def test_named_split_city_location_all_and_intersection():
    r = lambda spec: resolve_split(spec, SCENES, splits=LISTS)  # noqa: E731
    assert r("train") == {"scene-b1", "scene-s1"}  # scene-x is not in this dataset
    assert r("val") == {"scene-b2", "scene-s2"}
    assert r("city:boston") == {"scene-b1", "scene-b2"}
    assert r("city:singapore") == {"scene-s1", "scene-s2"}
    assert r("location:singapore-queenstown") == {"scene-s2"}
    assert r("all") == {s["name"] for s in SCENES}
    assert r("train&city:boston") == {"scene-b1"}
    assert r(" val & city:singapore & location:singapore-queenstown ") == {"scene-s2"}


def test_unknown_names_and_empty_selections_are_errors():
    with pytest.raises(VLPError, match=r"unknown split 'test' \(splits: train, val"):
        resolve_split("test", SCENES, splits=LISTS)
    with pytest.raises(VLPError, match="unknown city 'paris'"):
        resolve_split("city:paris", SCENES, splits=LISTS)
    with pytest.raises(VLPError, match="unknown location 'mars'"):
        resolve_split("location:mars", SCENES, splits=LISTS)
    with pytest.raises(VLPError, match="selects no scene"):
        resolve_split("train&location:singapore-queenstown", SCENES, splits=LISTS)
    with pytest.raises(VLPError, match="empty term"):
        resolve_split("train&", SCENES, splits=LISTS)


def test_split_column_prefers_train_val_test_then_mini():
    lists = {"mini_train": ["a"], "train": ["a", "b"], "val": ["c"], "train_detect": ["d"]}
    assert scene_split_names(["a", "b", "c", "d", "e"], lists, "v1.0-trainval") == ["train", "train", "val",
                                                                                     "train_detect", ""]
    assert scene_split_names(["a", "b"], lists, "v1.0-mini")[0] == "mini_train"


def test_split_lists_come_from_vlp_splits_json_else_the_official_file(tmp_path, monkeypatch):
    (tmp_path / "v").mkdir()
    official = tmp_path / "nuscenes_splits.json"
    monkeypatch.setattr(splits_mod, "OFFICIAL_SPLITS", official)
    with pytest.raises(VLPError, match="no split lists: neither .*vlp_splits.json nor .*nuscenes_splits.json"):
        load_split_lists(tmp_path, "v")
    official.write_text(json.dumps({"train": ["o1"], "val": ["o2"], "_source": "nuscenes-devkit"}))
    assert load_split_lists(tmp_path, "v")[0] == {"train": ["o1"], "val": ["o2"]}
    (tmp_path / "v" / "vlp_splits.json").write_text(json.dumps({"train": ["s1"], "val": []}))
    lists, src = load_split_lists(tmp_path, "v")
    assert lists == {"train": ["s1"], "val": []} and src.endswith("vlp_splits.json")
    (tmp_path / "v" / "vlp_splits.json").write_text(json.dumps({"train": "s1"}))
    with pytest.raises(VLPError, match="split 'train' must be a list"):
        load_split_lists(tmp_path, "v")


def test_samples_table_carries_split_city_and_the_split_lists(tmp_path):
    fx = NuscFixture()
    fx.add_scene("scene-b", "boston-seaport", poses=[(0, 0, 0), (5, 0, 0)])
    fx.add_scene("scene-s", "singapore-onenorth", poses=[(0, 0, 0)])
    fx.add_scene("scene-h", "singapore-hollandvillage", poses=[(0, 0, 0)])
    fx.splits = {"train": ["scene-b", "scene-h"], "val": ["scene-s"], "hard": ["scene-h"]}
    root = fx.write(tmp_path / "root")
    build_tables(root, None, tmp_path / "work", progress=False)
    s = load_table(tmp_path / "work", "samples")
    rows = {r["scene_name"]: r for r in s.select(["scene_name", "split", "city"]).to_pylist()}
    assert rows["scene-b"] == {"scene_name": "scene-b", "split": "train", "city": "boston"}
    assert rows["scene-s"]["split"] == "val" and rows["scene-s"]["city"] == "singapore"
    assert resolve_split("train&city:singapore", s) == {"scene-h"}
    assert resolve_split("hard", s) == {"scene-h"}             # lists stored in the table's metadata
    assert resolve_split("val", s.replace_schema_metadata({})) == {"scene-s"}  # fallback: the split column


def test_the_official_lists_are_shipped_with_trainval_sizes():
    lists, src = load_split_lists("/nonexistent", "v1.0-trainval")
    assert src.endswith("data/nuscenes_splits.json")
    assert (len(lists["train"]), len(lists["val"])) == (700, 150) and not set(lists["train"]) & set(lists["val"])
