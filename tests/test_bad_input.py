"""Bad input: one-line errors naming file, table, token and field (exit 2), or warnings with counts."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cli import main
from vlp.core.errors import VLPError
from data.tables import build_tables, load_table
from nusc_fixture import NuscFixture

REPO = Path(__file__).resolve().parents[1]


def dataset(tmp_path, **kw):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0, 0, 0), (5, 0, 0)])
    fx.add_instance("vehicle.car", [(toks[0], (10, 0, 0), 0.0), (toks[1], (12, 0, 0), 0.0)])
    return fx, toks


def edit(root, table, fn):
    p = root / "v1.0-fixture" / f"{table}.json"
    recs = json.loads(p.read_text())
    fn(recs)
    p.write_text(json.dumps(recs))  # json.dumps writes NaN / Infinity literals as Python does


def cli_error(root, tmp_path, capsys) -> str:
    rc = main(["build-tables", "--dataroot", str(root), "--work", str(tmp_path / "work"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    errors = [line for line in err if line.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in "\n".join(err)
    assert not (tmp_path / "work" / "tables" / "manifest.json").exists()
    return errors[0]


def test_missing_table(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root", skip=("sample_annotation",))
    msg = cli_error(root, tmp_path, capsys)
    assert "v1.0-fixture/sample_annotation.json: missing table 'sample_annotation'" in msg


def test_malformed_json_names_file_line_and_column(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")
    p = root / "v1.0-fixture" / "instance.json"
    p.write_text(p.read_text()[:-5])
    msg = cli_error(root, tmp_path, capsys)
    assert "v1.0-fixture/instance.json: malformed JSON at line" in msg and "column" in msg
    assert "table 'instance'" in msg


def test_dangling_sample_token_of_an_annotation(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")

    def dangle(recs):
        recs[1]["sample_token"] = "sample-gone"
    edit(root, "sample_annotation", dangle)
    tok = fx.tables["sample_annotation"][1]["token"]
    msg = cli_error(root, tmp_path, capsys)
    assert f"sample_annotation.json: token '{tok}' field 'sample_token': sample 'sample-gone' does not exist" in msg


@pytest.mark.parametrize("field,value,problem", [
    ("translation", [float("nan"), 0.0, 0.0], "non-finite value"),
    ("size", [2.0, float("inf"), 1.5], "non-finite value"),
    ("translation", [1.0, 2.0], "expected a list of 3 numbers"),
    ("rotation", [1.0, 0.0, 0.0, 0.5], "non-unit quaternion (norm 1.11803)"),
])
def test_bad_box_values(tmp_path, capsys, field, value, problem):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")

    def bad(recs):
        recs[0][field] = value
    edit(root, "sample_annotation", bad)
    tok = fx.tables["sample_annotation"][0]["token"]
    msg = cli_error(root, tmp_path, capsys)
    assert f"sample_annotation.json: token '{tok}' field '{field}': {problem}" in msg


def test_non_unit_ego_pose_quaternion(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")
    edit(root, "ego_pose", lambda recs: recs[0].update(rotation=[0.0, 0.0, 0.0, 0.0]))
    msg = cli_error(root, tmp_path, capsys)
    assert f"ego_pose.json: token '{fx.tables['ego_pose'][0]['token']}' field 'rotation': non-unit quaternion" in msg


def test_missing_field_names_the_record(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")
    edit(root, "sample_annotation", lambda recs: recs[1].pop("instance_token"))
    msg = cli_error(root, tmp_path, capsys)
    assert f"token '{fx.tables['sample_annotation'][1]['token']}' field 'instance_token': missing field" in msg


def test_unknown_location(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")
    edit(root, "log", lambda recs: recs[0].update(location="atlantis"))
    msg = cli_error(root, tmp_path, capsys)
    assert f"log.json: token '{fx.tables['log'][0]['token']}' field 'location': unknown location 'atlantis'" in msg
    assert "scene-0001" in msg


def test_missing_map_expansion(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")
    (root / "maps" / "expansion" / "boston-seaport.json").unlink()
    msg = cli_error(root, tmp_path, capsys)
    assert "boston-seaport.json: map expansion of location 'boston-seaport' is missing" in msg


def test_empty_scene_is_skipped_with_a_warning(tmp_path, caplog):
    fx, _ = dataset(tmp_path)
    fx.add_scene("scene-empty", "boston-seaport", poses=[])
    root = fx.write(tmp_path / "root")
    man = build_tables(root, None, tmp_path / "work", progress=False)
    assert any("skipped 1 empty scene(s) with no keyframes: scene-empty" in w for w in man["warnings"])
    logged = [r for r in caplog.records if "skipped 1 empty scene" in r.getMessage()]  # logged (vlp.core.log) too
    assert [r.levelname for r in logged] == ["WARNING"] and not logged[0].getMessage().startswith("warning")
    assert set(load_table(tmp_path / "work", "samples").column("scene_name").to_pylist()) == {"scene-0001"}


def test_nan_velocities_are_counted_in_a_warning(tmp_path):
    fx, toks = dataset(tmp_path)
    fx.add_instance("animal", [(toks[0], (3, 3, 0), 0.0)])
    man = build_tables(fx.write(tmp_path / "root"), None, tmp_path / "work", progress=False)
    assert any(w.startswith("1 of 3 annotations have no velocity") for w in man["warnings"])
    assert man["stats"]["agents_nan_velocity"] == 1
    # SQL sees the NaN too (Parquet min/max statistics would hide it from DuckDB's isnan)
    import duckdb

    f = tmp_path / "work" / "tables" / "agents.parquet"
    assert duckdb.sql(f"SELECT count(*) FROM '{f}' WHERE isnan(vx) AND isnan(vy)").fetchall() == [(1,)]


def test_the_cli_exits_2_with_one_line_and_no_traceback(tmp_path):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")
    edit(root, "sample", lambda recs: recs[0].update(next="sample-nowhere"))
    r = subprocess.run([sys.executable, "cli.py", "build-tables", "--dataroot", str(root), "--work",
                        str(tmp_path / "work"), "--quiet"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 2
    errors = [line for line in r.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in r.stderr
    assert "sample.json: token" in errors[0] and "field 'next': sample 'sample-nowhere' does not exist" in errors[0]


def test_vlperror_carries_a_single_line():
    with pytest.raises(VLPError) as e:
        from data.nuscenes import load
        load(Path("/nonexistent-root"), "v1.0-x", progress=False)
    assert "\n" not in str(e.value)


def test_dangling_next_annotation_names_the_field(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")
    edit(root, "sample_annotation", lambda recs: recs[0].update(next="ann-gone"))
    msg = cli_error(root, tmp_path, capsys)
    tok = fx.tables["sample_annotation"][0]["token"]
    assert f"token '{tok}' field 'next': sample_annotation 'ann-gone' does not exist" in msg


def test_duplicate_tokens_are_an_error(tmp_path, capsys):
    fx, _ = dataset(tmp_path)
    root = fx.write(tmp_path / "root")
    edit(root, "instance", lambda recs: recs.append(dict(recs[0])))
    msg = cli_error(root, tmp_path, capsys)
    assert f"instance.json: token '{fx.tables['instance'][0]['token']}' field 'token': duplicate token" in msg
