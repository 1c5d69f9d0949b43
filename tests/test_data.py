"""The driving dataset: images + calibration + GT + bank rows, checked when the index is built.

`build_work` writes a tiny WORK (derived tables, prompts, an embedding cache in the real file
formats) and a dataroot with small JPEGs, with known geometry, so expected values are
computed by hand. tests/test_train.py reuses it.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from vlp.core.errors import VLPError
from artifacts import commit_prompts, commit_tables

CAMS = (("CAM_FRONT", 0), ("CAM_FRONT_RIGHT", -55), ("CAM_FRONT_LEFT", 55), ("CAM_BACK", 180),
        ("CAM_BACK_LEFT", 110), ("CAM_BACK_RIGHT", -110))
FRONT_K = [1266.0, 0, 816, 0, 1266, 491, 0, 0, 1]
LABELS = ("car", "pedestrian", "truck", "", "barrier")  # '' = no detection class: no ALP prompt
LANES = (("lane_divider", [[-20.0, 3.0], [20.0, 3.0]]), ("road_divider", [[-25.0, -1.0], [25.0, -1.0]]),
         ("ped_crossing", [[12.0, -6.0], [15.0, -6.0], [15.0, 6.0], [12.0, 6.0]]),
         ("boundary", [[-30.0, -7.0], [30.0, -7.0]]))


pytestmark = pytest.mark.usefixtures("one_thread")


def cam2ego(yaw_deg: float) -> np.ndarray:
    """Camera (x right, y down, z forward) -> ego (x forward, y left, z up), 1.5 m ahead, 1.5 m high."""
    y = math.radians(yaw_deg)
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = rz @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    T[:3, 3] = (1.5, 0.0, 1.5)
    return T


def fake_embedding(text: str, dim: int) -> np.ndarray:
    """A deterministic unit vector per text (stands in for a frozen LM)."""
    seed = int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)
    v = np.random.default_rng(seed).standard_normal(dim).astype(np.float32)
    return v / np.linalg.norm(v)


def write_cache(work: Path, lm: str, texts: list[str], dim: int) -> None:
    """WORK/embeddings/<lm>/part-00000.parquet + manifest.json, as `cli.py embed` writes them."""
    import pyarrow as pa

    from data.io import sha256_file, write_json_atomic, write_parquet_atomic

    uniq = sorted(set(texts))
    hashes = [hashlib.sha256(t.encode()).hexdigest() for t in uniq]
    emb = np.stack([fake_embedding(t, dim) for t in uniq])
    d = work / "embeddings" / lm
    table = pa.table({"text_hash": hashes,
                      "embedding": pa.FixedSizeListArray.from_arrays(pa.array(emb.ravel()), dim),
                      "n_tokens": pa.array([len(t.split()) for t in uniq], pa.int32()),
                      "truncated": pa.array([False] * len(uniq))})
    write_parquet_atomic(d / "part-00000.parquet", table)
    write_json_atomic(d / "manifest.json", {
        "format": 1, "lm": lm, "spec": {"name": lm}, "weights": {"source": "test", "sha256": ""}, "dim": dim,
        "dtype": "float32", "pooling": "mean", "normalize": True, "max_length": 64, "software": "test",
        "rows": len(uniq), "shards": [{"file": "part-00000.parquet", "rows": len(uniq), "sha256": sha256_file(d / "part-00000.parquet")}]})


def build_work(root: Path, n_train: int = 8, n_val: int = 4, dim: int = 16, seed: int = 0,
               lm: str = "fake", image_wh=(160, 90)) -> tuple[Path, Path]:
    """A dataroot (JPEGs) and WORK (tables, prompts, `lm` cache) with `n_train` + `n_val` samples.

    Each sample: 5 agents (car, pedestrian, truck, a class-less one, barrier) at seeded
    positions, the four lane elements of LANES, ego going straight (command 2) at 2-8 m/s.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    from data.io import write_json_atomic, write_parquet_atomic

    rng = np.random.default_rng(seed)
    root = Path(root)
    dataroot, work = root / "dataroot", root / "work"
    S: dict = {k: [] for k in ("sample_token", "scene_token", "scene_name", "location", "city", "split", "ego_fut_traj",
                               "ego_fut_mask", "command", "command_id", "ego_status", "prev_sample_token",
                               "ego_translation", "ego_rotation", "can_bus", "ego_hist_traj", "ego_hist_mask")}
    C: dict = {k: [] for k in ("sample_token", "channel", "filename", "width", "height", "intrinsic", "cam2ego")}
    A: dict = {k: [] for k in ("token", "sample_token", "label", "x", "y", "z", "l", "w", "h", "yaw", "in_range")}
    L: dict = {k: [] for k in ("token", "sample_token", "element_token", "kind", "points")}
    P: dict = {k: [] for k in ("key", "paradigm", "kind", "token", "sample_token", "city", "split", "variant", "text", "text_hash")}

    def prompt(paradigm, kind, token, sample, split, text):
        P["key"].append(f"{paradigm}/{kind}/full/{token}")
        for k, v in (("paradigm", paradigm), ("kind", kind), ("token", token), ("sample_token", sample), ("city", "boston"),
                     ("split", split), ("variant", "full"), ("text", text), ("text_hash", hashlib.sha256(text.encode()).hexdigest())):
            P[k].append(v)

    for i in range(n_train + n_val):
        tok, split = f"sample-{i:03d}", "train" if i < n_train else "val"
        scene = f"scene-{i // 2:04d}"
        v = float(rng.uniform(2, 8))
        t = np.arange(1, 7) * 0.5
        traj = np.stack([v * t, 0.02 * (v * t) ** 2 * (1 if i % 2 else -1)], -1)
        for k, val in (("sample_token", tok), ("scene_token", scene), ("scene_name", scene), ("location", "boston-seaport"),
                       ("city", "boston"), ("split", split), ("ego_fut_traj", traj.tolist()), ("ego_fut_mask", [True] * 6),
                       ("command", "straight"), ("command_id", 2), ("ego_status", [v, 0, 0, 0, 0, v])):
            S[k].append(val)
        # two keyframes per scene, 0.5 s apart, driving along global +x (identity rotation)
        second = i % 2 == 1
        hist = [[-v * 0.5, 0.0]] + [[0.0, 0.0]] * 3 if second else [[0.0, 0.0]] * 4
        for k, val in (("prev_sample_token", f"sample-{i - 1:03d}" if second else ""),
                       ("ego_translation", [100.0 * i + (v * 0.5 if second else 0.0), 0.0, 0.0]), ("ego_rotation", [1.0, 0, 0, 0]),
                       ("can_bus", [v, 0, 0, 0, v * 0.5 if second else 0, 0, 0, v, 0]), ("ego_hist_traj", hist),
                       ("ego_hist_mask", [second, False, False, False])):
            S[k].append(val)
        prompt("alp", "ego", tok, tok, split, f"the ego car drives at {v:.0f} m/s")
        prompt("slp", "ego", tok, tok, split, f"go straight at {v:.0f} m/s, then {traj[-1, 0]:.0f} m ahead")
        for ch, yaw in CAMS:
            fn = f"samples/{ch}/{tok}.jpg"
            (dataroot / fn).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.integers(0, 255, (image_wh[1], image_wh[0], 3), dtype=np.uint8)).save(dataroot / fn, quality=80)
            for k, val in (("sample_token", tok), ("channel", ch), ("filename", fn), ("width", 1600), ("height", 900),
                           ("intrinsic", FRONT_K), ("cam2ego", cam2ego(yaw).ravel().tolist())):
                C[k].append(val)
        for j, label in enumerate(LABELS):
            atok = f"ann-{i:03d}-{j}"
            x, y, yaw = float(rng.uniform(-25, 25)), float(rng.uniform(-12, 12)), float(rng.uniform(-3, 3))
            lw = {"pedestrian": (0.8, 0.8)}.get(label, (4.5, 2.0))
            for k, val in (("token", atok), ("sample_token", tok), ("label", label), ("x", x), ("y", y), ("z", 0.0),
                           ("l", lw[0]), ("w", lw[1]), ("h", 1.6), ("yaw", yaw), ("in_range", True)):
                A[k].append(val)
            if label:
                prompt("alp", "fg", atok, tok, split, f"a {label} {'ahead' if x > 0 else 'behind'}")
        for j, (kind, pts) in enumerate(LANES):
            ltok = f"{tok}/elem-{j}"
            for k, val in (("token", ltok), ("sample_token", tok), ("element_token", f"elem-{j}"), ("kind", kind), ("points", pts)):
                L[k].append(val)
            prompt("alp", "lane", ltok, tok, split, f"a {kind.replace('_', ' ')}")  # identical texts across samples

    def fsl(values, *shape, t=pa.float32()):
        arr = pa.array(np.asarray(values).ravel().tolist(), t)
        for n in reversed(shape):
            arr = pa.FixedSizeListArray.from_arrays(arr, n)
        return arr

    tables = {
        "samples": pa.table({**{k: S[k] for k in ("sample_token", "scene_token", "scene_name", "location", "city", "split", "command")},
                             "ego_fut_traj": fsl(S["ego_fut_traj"], 6, 2), "ego_fut_mask": fsl(S["ego_fut_mask"], 6, t=pa.bool_()),
                             "command_id": pa.array(S["command_id"], pa.int32()), "ego_status": fsl(S["ego_status"], 6),
                             "prev_sample_token": S["prev_sample_token"],
                             "ego_translation": fsl(S["ego_translation"], 3, t=pa.float64()),
                             "ego_rotation": fsl(S["ego_rotation"], 4, t=pa.float64()), "can_bus": fsl(S["can_bus"], 9),
                             "ego_hist_traj": fsl(S["ego_hist_traj"], 4, 2),
                             "ego_hist_mask": fsl(S["ego_hist_mask"], 4, t=pa.bool_())}),
        "cameras": pa.table({**{k: C[k] for k in ("sample_token", "channel", "filename")},
                             "width": pa.array(C["width"], pa.int32()), "height": pa.array(C["height"], pa.int32()),
                             "intrinsic": fsl(C["intrinsic"], 9), "cam2ego": fsl(C["cam2ego"], 16)}),
        "agents": pa.table({k: (pa.array(v, pa.float32()) if k in ("x", "y", "z", "l", "w", "h", "yaw") else v) for k, v in A.items()}),
        "lanes": pa.table({**{k: L[k] for k in ("token", "sample_token", "element_token", "kind")},
                           "points": pa.array(L["points"], pa.list_(pa.list_(pa.float32(), 2)))}),
    }
    for name, table in tables.items():
        write_parquet_atomic(work / "tables" / f"{name}.parquet", table)
    from data.tables import TablesConfig

    cfg = TablesConfig()  # the range the dataset checks the model grid against
    commit_tables(work, source="tests/test_data.py", config={"x_range": list(cfg.x_range), "y_range": list(cfg.y_range)})
    write_parquet_atomic(work / "prompts" / "prompts.parquet", pa.table(P))
    commit_prompts(work)
    write_cache(work, lm, P["text"], dim)
    return dataroot, work


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_work(tmp_path_factory.mktemp("world"))


def tiny_cfg(dataroot, work, **changes):
    from vlp.model import config as C

    cfg = C.build("tiny", {"data": {"dataroot": str(dataroot), "work": str(work), "lm": "fake"}})
    return C.apply(cfg, changes) if changes else cfg


def dataset(world, split="train", **changes):
    from vlp.core.bank import TextBank
    from vlp.model.data import DrivingDataset

    cfg = tiny_cfg(*world, **changes)
    bank = TextBank.load(world[1], "fake", progress=False) if cfg.vlp.mode != "none" else None
    return DrivingDataset(cfg, split, bank=bank), bank


def test_items_hold_resized_images_scaled_intrinsics_and_the_ego_gt(world):
    ds, _ = dataset(world)
    assert len(ds) == 8
    it = ds[0]
    assert it["images"].shape == (6, 3, 72, 128) and it["images"].dtype == np.uint8
    K = it["intrinsics"][0]  # CAM_FRONT, 1600x900 -> 128x72: factor 0.08 on both axes
    np.testing.assert_allclose(K, [[1266 * 0.08, 0, 816 * 0.08], [0, 1266 * 0.08, 491 * 0.08], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(it["cam2ego"][0], cam2ego(0), atol=1e-6)
    np.testing.assert_allclose(it["cam2ego"][3], cam2ego(180), atol=1e-6)  # CAMERAS order, not table order
    assert it["traj"].shape == (6, 2) and it["traj_mask"].all() and it["command"] == 2


def test_split_specs_select_samples_by_scene(world):
    assert len(dataset(world, "val")[0]) == 4
    assert len(dataset(world, "all")[0]) == 12
    with pytest.raises(VLPError, match="split"):
        dataset(world, "city:singapore")


def test_occupancy_gt_is_the_rasterised_agents_and_map(world):
    from data.tables import load_table
    from vlp.core.raster import box_masks, polygon_masks, polyline_masks

    ds, _ = dataset(world)
    occ = ds[1]["occ"]  # (5, 50, 25)
    assert occ.shape == (5, 50, 25) and occ.dtype == bool
    agents = load_table(world[1], "agents").to_pylist()
    mine = [a for a in agents if a["sample_token"] == "sample-001"]
    box = lambda a: [a["x"], a["y"], a["l"], a["w"], a["yaw"]]
    vehicles = np.array([box(a) for a in mine if a["label"] in ("car", "truck")])
    np.testing.assert_array_equal(occ[0], box_masks(vehicles, ds.grid).any(0))  # barrier / class-less are not vehicles
    np.testing.assert_array_equal(occ[1], box_masks(np.array([box(a) for a in mine if a["label"] == "pedestrian"]), ds.grid)[0])
    dividers = [np.array(p) for k, p in LANES if k in ("lane_divider", "road_divider")]
    np.testing.assert_array_equal(occ[2], polyline_masks(dividers, ds.grid, 1.0).any(0))
    np.testing.assert_array_equal(occ[3], polygon_masks([np.array(LANES[2][1])], ds.grid)[0])
    # boundary y = -7 m: column floor((-7 + 15) / 1.2) = 6 along every row
    assert occ[4][:, 6].all() and occ[4].sum(1).max() <= 2


def test_alp_and_slp_keys_resolve_to_bank_rows_at_index_build(world):
    ds, bank = dataset(world)
    it = ds[2]
    tok = "sample-002"
    # ego first, then the 4 agents with a class (in table order), then the 4 lane elements
    keys = [f"alp/ego/full/{tok}"] + [f"alp/fg/full/ann-002-{j}" for j in (0, 1, 2, 4)] + \
           [f"alp/lane/full/{tok}/elem-{j}" for j in range(4)]
    np.testing.assert_array_equal(it["alp_rows"], bank.rows(keys))
    assert it["alp_masks"].shape == (9, 50, 25) and it["alp_masks"].reshape(9, -1).any(1).all()
    assert it["slp_row"] == bank.rows([f"slp/ego/full/{tok}"])[0]
    # identical lane texts share a row across samples (the losses do not treat them as negatives)
    np.testing.assert_array_equal(ds[3]["alp_rows"][-4:], it["alp_rows"][-4:])
    # the ego mask is the ego footprint at the origin: x in [-0.602, 3.482] m holds the row centres
    # -0.6, 0.6, 1.8, 3.0 (rows 24..27); y in [-0.925, 0.925] m only the column centre 0.0 (col 12)
    ego = it["alp_masks"][0]
    assert ego[24:28, 12].all() and ego.sum() == 4


def test_a_smaller_model_grid_keeps_the_prompted_agents_inside_it(world):
    full, _ = dataset(world)
    small, _ = dataset(world, model={"x_range": [-15.0, 15.0], "y_range": [-6.0, 6.0]})
    kept = total = 0
    for a, b in zip(full.items, small.items):
        inside = (np.abs(a.fg_boxes[:, 0]) <= 15) & (np.abs(a.fg_boxes[:, 1]) <= 6)
        np.testing.assert_array_equal(b.fg_boxes, a.fg_boxes[inside])
        assert len(b.fg_rows) == len(b.fg_boxes)  # their keys resolved to bank rows, one each
        kept, total = kept + int(inside.sum()), total + len(a.fg_boxes)
    assert 0 < kept < total


def test_a_model_grid_beyond_the_tables_range_is_an_error_naming_both_ranges_and_the_fix(world):
    with pytest.raises(VLPError, match=r"model grid x_range \[-40.0, 40.0\] y_range \[-15.0, 15.0\] reaches beyond .*"
                                       r"x_range \[-30.0, 30.0\] y_range \[-15.0, 15.0\], .*tables/manifest.json.*"
                                       r"build-prompts .*--x-range=-40,40 --y-range=-15,15"):
        dataset(world, model={"x_range": [-40.0, 40.0]})


def test_collate_concatenates_agents_with_their_batch_index(world):
    from vlp.model.data import collate

    ds, _ = dataset(world)
    b = collate([ds[0], ds[1]])
    assert b["images"].shape == (2, 6, 3, 72, 128)
    n0 = len(ds[0]["alp_rows"])
    assert b["alp_masks"].shape[0] == b["alp_batch"].shape[0] == b["alp_rows"].shape[0] == n0 + len(ds[1]["alp_rows"])
    assert b["alp_batch"][:n0].eq(0).all() and b["alp_batch"][n0:].eq(1).all()
    assert b["slp_rows"].shape == (2,) and b["occ"].shape == (2, 5, 50, 25)


def test_no_vlp_needs_no_bank_and_carries_no_rows(world):
    ds, bank = dataset(world, vlp={"mode": "none"})
    assert bank is None and "alp_rows" not in ds[0] and "slp_row" not in ds[0]


def test_a_missing_image_is_an_error_naming_it_or_skipped_and_counted(tmp_path):
    dataroot, work = build_work(tmp_path, n_train=4, n_val=0)
    gone = dataroot / "samples" / "CAM_BACK" / "sample-001.jpg"
    gone.unlink()
    with pytest.raises(VLPError, match=r"missing image file .*CAM_BACK/sample-001\.jpg.*--skip-missing"):
        dataset((dataroot, work))
    ds, _ = dataset((dataroot, work), data={"skip_missing": True})
    assert len(ds) == 3 and ds.n_skipped == 1
    assert "sample-001" not in [it.token for it in ds.items]


def test_missing_embeddings_fail_at_start_up_with_counts_and_the_command(tmp_path):
    import pyarrow as pa

    from vlp.core.bank import TextBank

    dataroot, work = build_work(tmp_path, n_train=4, n_val=0)
    texts = pa.parquet.read_table(work / "prompts" / "prompts.parquet").column("text").to_pylist()
    write_cache(work, "fake", [t for t in texts if not t.startswith("a car")], 16)  # lose the cars' texts
    with pytest.raises(VLPError, match=r"have no embedding.*cli.py embed --work .* --lm fake"):
        TextBank.load(work, "fake", progress=False)


def test_the_image_cache_holds_exactly_the_decoded_pixels_and_is_built_once(tmp_path, monkeypatch):
    import vlp.model.data as D
    import vlp.model.image_cache as IC

    dataroot, work = build_work(tmp_path, n_train=4, n_val=0)
    ds, _ = dataset((dataroot, work), vlp={"mode": "none"})
    direct = np.stack([ds.load_images(it) for it in ds.items])  # (4, 6, 3, H, W) decoded from the JPEGs
    cached = np.stack([ds[i]["images"] for i in range(len(ds))])
    np.testing.assert_array_equal(cached, direct)
    root = work / "cache" / "images" / f"72x128-v{IC.FORMAT}"
    m = json.loads((root / "manifest.json").read_text())
    assert sum(s["rows"] for s in m["shards"]) == len({*ds.image_rows.ravel()}) == 24
    # a second run (another process would be the same) decodes nothing: every key is committed
    for where in (IC, D):  # the cache's build and the dataset's uncached path
        monkeypatch.setattr(where, "decode_resized", lambda *a: pytest.fail("decoded again"))
    ds2, _ = dataset((dataroot, work), vlp={"mode": "none"})
    np.testing.assert_array_equal(ds2[3]["images"], direct[3])
    # the images are content-addressed: a copied dataroot reuses the same rows
    import shutil

    shutil.copytree(dataroot, tmp_path / "copy")
    ds3, _ = dataset((tmp_path / "copy", work), vlp={"mode": "none"})
    np.testing.assert_array_equal(ds3.image_rows, ds.image_rows)


def test_a_killed_image_cache_build_commits_nothing_and_a_corrupt_shard_is_refused(tmp_path, monkeypatch):
    import vlp.model.image_cache as IC

    dataroot, work = build_work(tmp_path, n_train=4, n_val=0)
    real = IC.decode_resized
    calls = []

    def dies_on_the_fifth(*a):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt  # as a kill mid-shard
        return real(*a)

    monkeypatch.setattr(IC, "decode_resized", dies_on_the_fifth)
    with pytest.raises(KeyboardInterrupt):
        dataset((dataroot, work), vlp={"mode": "none"})
    root = work / "cache" / "images" / f"72x128-v{IC.FORMAT}"
    assert not (root / "manifest.json").exists() and not list(root.glob("part-*"))  # nothing looks complete
    monkeypatch.setattr(IC, "decode_resized", real)
    ds, _ = dataset((dataroot, work), vlp={"mode": "none"})
    assert ds[0]["images"].shape == (6, 3, 72, 128)  # opened and read: every image checked against its CRC32
    shard = root / "part-00000.npy"
    st = shard.stat()
    data = bytearray(shard.read_bytes())
    data[-100] ^= 0xFF  # one flipped pixel byte in the last image, same size
    shard.write_bytes(bytes(data))
    os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns))  # and the same mtime: no stat can tell
    cache = IC.ImageCache(work, 72, 128)
    n = sum(s["rows"] for s in cache.read_manifest()["shards"])
    assert cache.get(np.arange(n - 1)).shape == (n - 1, 3, 72, 128)  # the other images still read
    with pytest.raises(VLPError, match=rf"image cache shard .*part-00000\.npy: image {n - 1} \(row {n - 1}\) does not "
                                       r"match its CRC32 .*delete .* and rerun"):
        cache.get([n - 1])
    ds, _ = dataset((dataroot, work), vlp={"mode": "none"})  # the same through the dataset, in a new one
    with pytest.raises(VLPError, match="does not match its CRC32"):
        for i in range(len(ds)):
            ds[i]


def test_an_image_cache_shard_from_before_per_image_crcs_is_hashed_at_open_with_a_warning(tmp_path, caplog):
    import vlp.model.image_cache as IC

    dataroot, work = build_work(tmp_path, n_train=2, n_val=0)
    ds, _ = dataset((dataroot, work), vlp={"mode": "none"})
    want = ds[1]["images"]
    root = work / "cache" / "images" / f"72x128-v{IC.FORMAT}"
    m = json.loads((root / "manifest.json").read_text())
    for s in m["shards"]:
        del s["crc32"]  # as committed by the version before
    (root / "manifest.json").write_text(json.dumps(m))
    ds, _ = dataset((dataroot, work), vlp={"mode": "none"})
    np.testing.assert_array_equal(ds[1]["images"], want)
    assert any("has no per-image CRCs" in r.getMessage() for r in caplog.records)
    shard = root / "part-00000.npy"
    data = bytearray(shard.read_bytes())
    data[-100] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(VLPError, match=r"part-00000\.npy does not match its sha256"):
        IC.ImageCache(work, 72, 128).get([0])


def test_history_frames_follow_prev_tokens_repeat_at_a_scene_start_and_carry_the_pose_delta(world):
    from vlp.model.data import collate, history_indices

    ds, _ = dataset(world, model={"history": 2})
    toks = [it.token for it in ds.items]
    # two keyframes per scene: sample-001's history is [sample-000, sample-000 (repeated: the scene starts)]
    i0, i1 = toks.index("sample-000"), toks.index("sample-001")
    assert ds.hist_idx[i1].tolist() == [i0, i0] and ds.hist_idx[i0].tolist() == [i0, i0]  # a first keyframe: itself
    it = ds[i1]
    assert it["hist_images"].shape == (2, 6, 3, 72, 128)
    np.testing.assert_array_equal(it["hist_images"][0], ds[i0]["images"])
    dx = float(ds.items[i1].pose[0, 3] - ds.items[i0].pose[0, 3])  # the ego drove dx metres along x
    np.testing.assert_allclose(it["hist_T"][0][:3, 3], [-dx, 0, 0], atol=1e-5)  # the previous frame sits dx behind
    np.testing.assert_allclose(ds[i0]["hist_T"][0], np.eye(4), atol=1e-6)  # its own frame: identity
    b = collate([ds[i0], ds[i1]])
    assert b["hist_T"].shape == (2, 2, 4, 4) and b["hist_cam2ego"].shape == (2, 2, 6, 4, 4)
    assert history_indices(ds.items, 0).shape == (len(ds), 0)
