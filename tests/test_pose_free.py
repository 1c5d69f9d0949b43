"""camera-only is pose-free: moving the ego poses by any amount changes no input a camera-only model receives.

A synthetic dataroot is copied with every ego_pose record moved (its own random translation of up to
+-5 m and rotation of up to +-0.5 rad about z), the tables are rebuilt from each, and every tensor the
dataset hands a camera-only model (the tiny preset, one history frame) is compared item by item. The
GT-future command (VAD's rule: computed from the future ego poses) is the one input that may change,
by definition; with `data.command=route` (the route's command, from the scene's metadata) nothing does.
The same comparison shows that camera+ego's inputs do move with the poses (the test can fail).
"""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("one_thread")

# the tensors of a dataset item that are model inputs (targets: traj, traj_mask, occ, depth, alp_*)
INPUTS = ("images", "intrinsics", "cam2ego", "ego_status", "can_bus", "ego_hist", "ego_hist_mask", "hist_images",
          "hist_intrinsics", "hist_cam2ego", "hist_T", "hist_can_bus")


@pytest.fixture(scope="module")
def two_worlds(synth_root, tmp_path_factory):
    from conftest import SYNTH_VERSION
    from data.tables import build_tables

    moved = tmp_path_factory.mktemp("moved_poses")
    for p in synth_root.iterdir():  # the same images and maps, other ego poses
        if p.name != SYNTH_VERSION:
            (moved / p.name).symlink_to(p)
    shutil.copytree(synth_root / SYNTH_VERSION, moved / SYNTH_VERSION)
    path = moved / SYNTH_VERSION / "ego_pose.json"
    poses = json.loads(path.read_text())
    rng = np.random.default_rng(7)
    for rec in poses:
        dx, dy = rng.uniform(-5, 5, 2)
        da = rng.uniform(-0.5, 0.5)
        w, x, y, z = rec["rotation"]
        yaw = 2 * math.atan2(z, w) + da
        rec["rotation"] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        rec["translation"] = [rec["translation"][0] + dx, rec["translation"][1] + dy, rec["translation"][2]]
    path.write_text(json.dumps(poses))
    works = []
    for root in (synth_root, moved):
        work = tmp_path_factory.mktemp("work")
        build_tables(root, SYNTH_VERSION, work, progress=False, jobs=1)
        works.append((root, work))
    return works


def items(root, work, regime: str, command: str = "gt-future"):
    from vlp.model.config import REGIMES, build
    from vlp.model.data import DrivingDataset

    cfg = build("tiny", {"model": dict(REGIMES[regime], history=1), "vlp": {"mode": "none"},
                         "data": {"dataroot": str(root), "work": str(work), "command": command}})
    ds = DrivingDataset(cfg, "all", verbose=False)
    return ds, [ds[i] for i in range(0, len(ds), 7)]


def differing(a: list, b: list, keys) -> set:
    out = set()
    for x, y in zip(a, b):
        assert x["sample_token"] == y["sample_token"]
        for k in keys:
            if (k in x) != (k in y) or (k in x and not np.array_equal(np.asarray(x[k]), np.asarray(y[k]))):
                out.add(k)
    return out


def test_moving_the_ego_poses_changes_no_camera_only_input(two_worlds):
    (r0, w0), (r1, w1) = two_worlds
    ds0, a = items(r0, w0, "camera-only")
    ds1, b = items(r1, w1, "camera-only")
    assert ds0.pose_free and len(a) == len(b) > 10
    assert {"images", "cam2ego", "hist_images", "hist_cam2ego", "hist_T"} <= set(a[0])
    assert differing(a, b, INPUTS) == set()
    # the GT-future command is computed from the future poses (VAD's rule), so it moves with them ...
    assert differing(a, b, ("command",)) == {"command"}
    # ... the route's command does not
    _, ra = items(r0, w0, "camera-only", command="route")
    _, rb = items(r1, w1, "camera-only", command="route")
    assert differing(ra, rb, INPUTS + ("command",)) == set()
    # camera-only's geometry is the static calibration: the same for every sample of a camera
    cams = np.stack([x["cam2ego"] for x in a])
    np.testing.assert_array_equal(cams, np.broadcast_to(cams[0], cams.shape))


def test_camera_and_ego_inputs_do_move_with_the_poses(two_worlds):
    (r0, w0), (r1, w1) = two_worlds
    _, a = items(r0, w0, "camera+ego")
    _, b = items(r1, w1, "camera+ego")
    assert {"cam2ego", "ego_status", "can_bus", "hist_T", "hist_cam2ego"} <= differing(a, b, INPUTS)
    assert differing(a, b, ("images", "intrinsics", "hist_images")) == set()
    # and camera+ego's cam2ego differs from the static calibration by the ego's motion between camera and lidar
    cams = np.stack([x["cam2ego"] for x in a])
    assert np.abs(cams - cams[:1]).max() > 1e-3
