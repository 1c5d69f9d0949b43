"""nuScenes-format input that real nuScenes never holds is one line naming the file, table, token and
field (issue 22); what real nuScenes may hold is a counted warning with the rule that handles it; the
synthetic world's own output gives no warning at all."""
from __future__ import annotations

import json

import pytest

from cli import main
from data.tables import build_tables
from test_bad_input import cli_error, dataset, edit

V = "v1.0-fixture"


def built(tmp_path, fx=None, splits=None):
    if fx is None:
        fx, _ = dataset(tmp_path)
    if splits is not None:
        fx.splits = splits
    return fx, fx.write(tmp_path / "root")


# ----------------------------------------------------------------------------- splits

@pytest.mark.parametrize("text, problem", [
    ('{"train": ["scene-0001"', "malformed JSON at line 1"),
    ('{"train": "scene-0001"}', "split 'train' must be a list of scene-name strings"),
    ('["scene-0001"]', "split file must be a JSON object"),
])
def test_a_malformed_vlp_splits_json_is_an_error(tmp_path, capsys, text, problem):
    _, root = built(tmp_path)
    (root / V / "vlp_splits.json").write_text(text)
    msg = cli_error(root, tmp_path, capsys)
    assert "vlp_splits.json" in msg and problem in msg


def test_a_split_naming_an_unknown_scene_is_an_error(tmp_path, capsys):
    _, root = built(tmp_path, splits={"train": ["scene-0001"], "val": ["scene-0099"]})
    msg = cli_error(root, tmp_path, capsys)
    assert f"{V}/vlp_splits.json: split 'val' names scene 'scene-0099', which scene.json does not have" in msg


def test_overlapping_train_and_val_are_an_error(tmp_path, capsys):
    _, root = built(tmp_path, splits={"train": ["scene-0001"], "val": ["scene-0001"]})
    msg = cli_error(root, tmp_path, capsys)
    assert "vlp_splits.json: splits 'train' and 'val' share scene 'scene-0001'; a scene belongs to one of them" in msg


def test_the_official_lists_may_name_scenes_a_partial_dataroot_lacks(tmp_path):
    """Real nuScenes: the official lists name all 1000 scenes; v1.0-mini holds 10 of them."""
    _, root = built(tmp_path)  # no vlp_splits.json: the official lists, which do not name scene-0001's peers here
    man = build_tables(root, None, tmp_path / "work", progress=False)
    assert man["tables"]["samples"]["rows"] == 2


# ----------------------------------------------------------------------------- tables

def test_duplicate_scene_names_are_an_error(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    fx.add_scene("scene-0001", "boston-seaport", poses=[(50, 0, 0)])
    _, root = built(tmp_path, fx)
    msg = cli_error(root, tmp_path, capsys)
    second = fx.tables["scene"][1]["token"]
    assert f"{V}/scene.json: token '{second}' field 'name': duplicate scene name 'scene-0001'" in msg


def test_a_dangling_map_log_is_an_error(tmp_path, capsys):
    _, root = built(tmp_path)
    edit(root, "map", lambda recs: recs[0]["log_tokens"].append("log-gone"))
    msg = cli_error(root, tmp_path, capsys)
    assert f"{V}/map.json: token 'map-0' field 'log_tokens': log 'log-gone' does not exist" in msg


@pytest.mark.parametrize("table, field, value, problem", [
    ("sample_annotation", "translation", "123", "expected a list of 3 numbers, got '123'"),
    ("sample_annotation", "translation", ["1", "2", "3"], "expected a list of 3 numbers"),
    ("sample_annotation", "translation", [2.0e7, 0.0, 0.0], "coordinate [20000000.0, 0.0] m is beyond 1e+05 m"),
    ("ego_pose", "translation", [0.0, -3.0e6, 0.0], "coordinate [0.0, -3000000.0] m is beyond 1e+05 m"),
])
def test_string_and_huge_coordinates_are_errors(tmp_path, capsys, table, field, value, problem):
    fx, root = built(tmp_path)
    edit(root, table, lambda recs: recs[0].update({field: value}))
    msg = cli_error(root, tmp_path, capsys)
    assert f"{V}/{table}.json: token '{fx.tables[table][0]['token']}' field '{field}': {problem}" in msg


def test_a_zero_size_box_is_kept_with_a_counted_warning(tmp_path):
    fx, root = built(tmp_path)
    edit(root, "sample_annotation", lambda recs: recs[0].update(size=[0.0, 4.0, 1.5]))
    man = build_tables(root, None, tmp_path / "work", progress=False)
    tok = fx.tables["sample_annotation"][0]["token"]
    assert any(w.startswith(f"1 of 2 annotations have a zero box size (first: token '{tok}'); kept")
               for w in man["warnings"])


@pytest.mark.parametrize("how, problem", [
    ("swapped", "is before the timestamp of the keyframe before it"),
    ("equal", "is equal to the timestamp of the keyframe before it"),
])
def test_keyframe_timestamps_must_increase_along_the_chain(tmp_path, capsys, how, problem):
    fx, root = built(tmp_path)

    def change(recs):
        recs[1]["timestamp"] = recs[0]["timestamp"] - (500_000 if how == "swapped" else 0)
    edit(root, "sample", change)
    msg = cli_error(root, tmp_path, capsys)
    assert f"{V}/sample.json: token '{fx.tables['sample'][1]['token']}' field 'timestamp': " in msg and problem in msg


def test_a_negative_timestamp_is_an_error(tmp_path, capsys):
    fx, root = built(tmp_path)
    edit(root, "sample", lambda recs: recs[0].update(timestamp=-5))
    msg = cli_error(root, tmp_path, capsys)
    assert f"{V}/sample.json: token '{fx.tables['sample'][0]['token']}' field 'timestamp': negative timestamp -5" in msg


def test_annotation_chains_must_be_consistent_acyclic_and_in_one_scene(tmp_path, capsys):
    fx, toks = dataset(tmp_path)
    other = fx.add_scene("scene-0002", "boston-seaport", poses=[(100, 0, 0)], t0_us=1_600_000_000_000_000)
    fx.add_instance("vehicle.car", [(other[0], (110, 0, 0), 0.0)])
    root = fx.write(tmp_path / "root")
    a0, a1, b0 = (r["token"] for r in fx.tables["sample_annotation"])
    src = json.loads((root / V / "sample_annotation.json").read_text())

    def case(fn, field, problem):
        recs = json.loads(json.dumps(src))
        fn({r["token"]: r for r in recs})
        (root / V / "sample_annotation.json").write_text(json.dumps(recs))
        msg = cli_error(root, tmp_path, capsys)
        assert f"sample_annotation.json: token " in msg and f"field '{field}'" in msg and problem in msg, msg

    case(lambda r: r[a1].update(prev=""), "next", f"names '{a1}', whose prev is '', not this annotation")
    case(lambda r: (r[a1].update(next=a0), r[a0].update(prev=a1)), "next", "whose sample is not later (a cyclic")
    case(lambda r: (r[a0].update(next=b0), r[b0].update(prev=a0, instance_token=r[a0]["instance_token"]),
                    r[a1].update(prev="")), "next", "an annotation in another scene's sample")


def test_build_prompts_over_a_tables_manifest_that_does_not_parse_is_refused(tmp_path, capsys):
    _, root = built(tmp_path)
    work = tmp_path / "work"
    build_tables(root, None, work, progress=False)
    (work / "tables" / "manifest.json").write_text('{"format": 3, "tables": ')
    assert main(["build-prompts", "--work", str(work), "--quiet"]) == 2
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("error: ")]
    assert len(lines) == 1 and f"{work / 'tables' / 'manifest.json'}: not valid JSON" in lines[0], err


def test_the_synthetic_world_passes_every_check_and_warns_only_what_real_nuscenes_does(synth_root_noimg, tmp_path):
    """No validation warning at all; the one warning left is nuScenes' own: instances seen in one
    keyframe only (as in real nuScenes) have no velocity (devkit box_velocity: NaN)."""
    man = build_tables(synth_root_noimg, None, tmp_path / "work", progress=False)
    assert [w for w in man["warnings"] if "annotations have no velocity (no prev/next annotation" not in w] == []
    assert man["stats"]["agents_nan_velocity"] < 0.01 * man["tables"]["agents"]["rows"]
