"""The nuScenes-format reader, geometry helpers and the category -> detection class mapping."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from data import geometry as G
from vlp.core.errors import VLPError
from data.labels import DETECTION_CLASSES, category_to_detection_name
from data.nuscenes import TABLES, load, load_map, resolve_version
from nusc_fixture import NuscFixture


def test_quaternion_of_a_quarter_turn_maps_x_to_y():
    q = [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]
    R = G.quat_to_matrix(q)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [-1, 0, 0], atol=1e-12)
    assert G.quat_yaw(q) == pytest.approx(math.pi / 2)


def test_yaw_round_trips_and_batches():
    yaws = np.array([-3.0, -1.0, 0.0, 0.5, 3.1])
    np.testing.assert_allclose(G.quat_yaw(G.yaw_to_quat(yaws)), yaws, atol=1e-12)
    assert G.quat_to_matrix(G.yaw_to_quat(yaws)).shape == (5, 3, 3)


def test_transform_inverse_and_global_to_ego():
    T = G.make_transform(G.yaw_to_quat(math.pi / 2), [100.0, 50.0, 0.0])   # ego at (100, 50) facing +y
    np.testing.assert_allclose(G.invert_transform(T) @ T, np.eye(4), atol=1e-12)
    # a point 10 m ahead of that ego is (100, 60) globally; 10 m to its left is (90, 50)
    np.testing.assert_allclose(G.apply_transform(T, [10, 0, 0]), [100, 60, 0], atol=1e-12)
    R = G.quat_to_matrix(G.yaw_to_quat(math.pi / 2))
    np.testing.assert_allclose(G.global_to_ego([[100, 60, 0], [90, 50, 0]], R, [100, 50, 0]),
                               [[10, 0, 0], [0, 10, 0]], atol=1e-12)
    np.testing.assert_allclose(G.wrap_angle(np.array([3 * math.pi / 2, -3 * math.pi / 2])),
                               [-math.pi / 2, math.pi / 2], atol=1e-12)


def test_detection_classes_follow_the_devkit_mapping_by_name():
    assert category_to_detection_name("vehicle.car") == "car"
    assert category_to_detection_name("vehicle.bus.bendy") == "bus"
    assert category_to_detection_name("vehicle.construction") == "construction_vehicle"
    assert category_to_detection_name("human.pedestrian.police_officer") == "pedestrian"
    assert category_to_detection_name("movable_object.trafficcone") == "traffic_cone"
    for none in ("human.pedestrian.stroller", "human.pedestrian.wheelchair", "human.pedestrian.personal_mobility",
                 "animal", "vehicle.emergency.police", "movable_object.debris", "static_object.bicycle_rack"):
        assert category_to_detection_name(none) == ""
    assert len(DETECTION_CLASSES) == 10


@pytest.fixture
def root(tmp_path):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0, 0, 0), (5, 0, 0)])
    fx.add_instance("vehicle.car", [(toks[0], (10, 0, 0), 0.0), (toks[1], (12, 0, 0), 0.0)])
    return fx.write(tmp_path / "root")


def test_reader_loads_all_13_tables_and_indexes_by_token(root):
    db = load(root, progress=False)
    assert set(db.records) == set(TABLES) and db.version == "v1.0-fixture"
    ann = db.records["sample_annotation"][0]
    assert db.get("sample_annotation", ann["token"]) is ann
    assert set(db.hashes) == {f"v1.0-fixture/{t}.json" for t in TABLES}
    rows = db.refs("sample_annotation", "sample_token", "sample")
    assert [db.records["sample"][r]["token"] for r in rows] == [a["sample_token"] for a in db.records["sample_annotation"]]
    with pytest.raises(VLPError, match="no such record"):
        db.get("sample", "nope")


def test_version_is_optional_only_when_the_dataroot_holds_one(root):
    assert resolve_version(root, None) == "v1.0-fixture"
    (root / "v1.0-other").mkdir()
    (root / "v1.0-other" / "scene.json").write_text("[]")
    with pytest.raises(VLPError, match="several versions.*--version"):
        resolve_version(root, None)
    with pytest.raises(VLPError, match="version folder missing"):
        resolve_version(root, "v1.0-trainval")


def test_map_expansion_layers_resolve_nodes(root):
    m = load_map(root, "boston-seaport")
    (tok, xy), = m.lines("lane_divider")
    assert tok == "ld-0" and xy.tolist() == [[-30, 0], [50, 0], [130, 0]]
    (tok, ext, holes), = m.polygons("ped_crossing")
    assert ext.shape == (4, 2) and holes == []
    with pytest.raises(VLPError, match="map expansion of location 'singapore-queenstown' is missing"):
        load_map(root, "singapore-queenstown")


def test_map_with_a_dangling_node_names_layer_token_and_field(root):
    p = root / "maps" / "expansion" / "boston-seaport.json"
    m = json.loads(p.read_text())
    m["line"][0]["node_tokens"].append("n-missing")
    p.write_text(json.dumps(m))
    with pytest.raises(VLPError, match=r"boston-seaport.json: layer 'line' token 'line-div' field 'node_tokens': "
                                       r"node 'n-missing' does not exist"):
        load_map(root, "boston-seaport").lines("lane_divider")


def test_keyframes_only_keeps_lidar_sweeps_and_drops_the_other_sweeps(root):
    import json as _json

    p = root / "v1.0-fixture" / "sample_data.json"
    sd = _json.loads(p.read_text())
    cam = next(r for r in sd if r["calibrated_sensor_token"] == "cs-CAM_FRONT")
    lidar = next(r for r in sd if r["calibrated_sensor_token"] == "cs-LIDAR_TOP")
    sweeps = [dict(cam, token="sd-cam-sweep", is_key_frame=False, ego_pose_token="ego-cam-sweep"),
              dict(lidar, token="sd-lidar-sweep", is_key_frame=False, ego_pose_token="ego-lidar-sweep")]
    p.write_text(_json.dumps(sd + sweeps))
    q = root / "v1.0-fixture" / "ego_pose.json"
    ep = _json.loads(q.read_text())
    q.write_text(_json.dumps(ep + [dict(ep[0], token="ego-cam-sweep"), dict(ep[0], token="ego-lidar-sweep")]))
    full = load(root, progress=False)
    kf = load(root, progress=False, keyframes_only=True)
    assert len(full.records["sample_data"]) == len(kf.records["sample_data"]) + 1
    assert "sd-lidar-sweep" in kf.index("sample_data") and "sd-cam-sweep" not in kf.index("sample_data")
    assert "ego-lidar-sweep" in kf.index("ego_pose") and "ego-cam-sweep" not in kf.index("ego_pose")
    assert "ego-cam-sweep" in full.index("ego_pose")
    assert len(kf.records["ego_pose"]) == len(full.records["ego_pose"]) - 1
    assert kf.hashes == full.hashes  # hashes are of the files' bytes, not of what was kept
