#!/usr/bin/env bash
# Load a (synthetic) nuScenes-format dataroot with the official nuscenes-devkit and query it.
# usage: scripts/check_devkit.sh DATAROOT [VERSION]   (VERSION defaults to v1.0-synth)
# The devkit pins numpy<2, so it lives in its own venv (DEVKIT_PY, default /work/devkit-venv/bin/python):
#   python3 -m venv /work/devkit-venv && /work/devkit-venv/bin/pip install nuscenes-devkit
set -euo pipefail
ROOT="${1:?usage: $0 DATAROOT [VERSION]}"
VERSION="${2:-v1.0-synth}"
PY="${DEVKIT_PY:-/work/devkit-venv/bin/python}"
if [ ! -x "$PY" ]; then
  echo "error: no devkit python at $PY (set DEVKIT_PY or create the venv: see the header of $0)" >&2
  exit 2
fi
exec "$PY" - "$ROOT" "$VERSION" <<'PYEOF'
import sys
import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.map_expansion import arcline_path_utils

root, version = sys.argv[1], sys.argv[2]
nusc = NuScenes(version=version, dataroot=root, verbose=True)
print(f"scenes {len(nusc.scene)}  samples {len(nusc.sample)}  sample_data {len(nusc.sample_data)}  "
      f"annotations {len(nusc.sample_annotation)}  instances {len(nusc.instance)}")
scene = nusc.scene[0]
log = nusc.get("log", scene["log_token"])
sample = nusc.get("sample", scene["first_sample_token"])
print(f"scene {scene['name']} at {log['location']}: {scene['nbr_samples']} samples; '{scene['description']}'")
print("sample.data channels:", sorted(sample["data"]))
ann = nusc.get("sample_annotation", sample["anns"][0])
box = nusc.get_box(ann["token"])
print(f"annotation {ann['category_name']}: center {np.round(box.center, 2).tolist()} wlh {np.round(box.wlh, 2).tolist()} "
      f"yaw {box.orientation.yaw_pitch_roll[0]:.3f} lidar_pts {ann['num_lidar_pts']}")
inst = next(i for i in nusc.instance if i["nbr_annotations"] >= 3)
mid = nusc.get("sample_annotation", inst["first_annotation_token"])
if mid["next"]:
    mid = nusc.get("sample_annotation", mid["next"])
print("box_velocity of its instance's 2nd annotation:", np.round(nusc.box_velocity(mid["token"]), 3).tolist())
cam = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
path, boxes, K = nusc.get_sample_data(cam["token"])
print(f"CAM_FRONT {cam['width']}x{cam['height']} {path.split('/')[-1]}: {len(boxes)} boxes in view, fx={K[0, 0]:.1f}")
ego = nusc.get("ego_pose", cam["ego_pose_token"])
print("ego pose at CAM_FRONT:", np.round(ego["translation"], 2).tolist(), "dt to lidar (us):",
      cam["timestamp"] - nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["timestamp"])

for loc in sorted({l["location"] for l in nusc.log}):
    m = NuScenesMap(dataroot=root, map_name=loc)
    sizes = {k: len(getattr(m, k)) for k in ("lane", "lane_connector", "road_segment", "ped_crossing",
                                             "walkway", "lane_divider", "road_divider", "stop_line")}
    print(f"map {loc}: version {m.version} canvas {m.canvas_edge} {sizes}")
    sc = next(s for s in nusc.scene if nusc.get("log", s["log_token"])["location"] == loc)
    first = nusc.get("sample", sc["first_sample_token"])
    x, y, _ = nusc.get("ego_pose", nusc.get("sample_data", first["data"]["LIDAR_TOP"])["ego_pose_token"])["translation"]
    rec = m.get_records_in_patch((x - 30, y - 30, x + 30, y + 30), ["lane", "ped_crossing", "road_divider"])
    print(f"  records in a 60 m patch around the ego of {sc['name']} at ({x:.0f}, {y:.0f}):", {k: len(v) for k, v in rec.items()})
    lane = m.lane[0]
    print("  a lane record:", {k: lane[k] for k in ("token", "lane_type", "polygon_token")},
          "length", round(arcline_path_utils.length_of_lane(m.arcline_path_3[lane["token"]]), 1), "m")
    closest = m.get_closest_lane(x, y, radius=5)
    print("  closest lane to that ego:", closest or "(none within 5 m)",
          "outgoing", len(m.get_outgoing_lane_ids(closest)) if closest else "-")
    on = m.layers_on_point(x, y)
    print("  layers on that point:", sorted(k for k, v in on.items() if v))
    poses = m.discretize_lanes([lane["token"]], 1.0)[lane["token"]]
    print(f"  discretized lane: {len(poses)} poses")
print("devkit check: OK")
PYEOF
