"""CAM_FRONT's horizon band seen sharper (issue 19, `model.front_band`): where the band is, what the dataset
hands the model, what the blind twins do with it, and that the stop target trains the band's path."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from vlp.core.errors import VLPError
from vlp.model.band import BELOW_PX, LAMP_TOP_M, NEAREST_M, band_geometry

pytestmark = pytest.mark.usefixtures("one_thread")

LAMPS_M = (2.95, 3.85)  # the synthetic world's green and red lamp centres above the road (data/synth_map.py)


def _front_calibration(size=(400, 225)):
    from data.synth import camera_calibration, camera_rig

    c = camera_calibration("", "", camera_rig(size)["CAM_FRONT"])
    return np.array(c["camera_intrinsic"]), float(c["translation"][2])


def test_the_band_holds_every_lamp_from_8_m_on_at_the_jpegs_resolution():
    K, cam_h = _front_calibration()
    H, r0, r1 = band_geometry(K, 400, 225, cam_h, 400)
    assert H == 225 and 0 <= r0 < r1 <= H
    for d in (NEAREST_M, 10.0, 25.0, 60.0, 200.0):
        for h in LAMPS_M:
            v = K[1, 2] - K[1, 1] * (h - cam_h) / d  # the lamp's image row
            assert r0 <= v < r1, (d, h, v, r0, r1)
    # a lamp nearer than NEAREST_M is above the band; the road 10 m ahead is below it
    assert K[1, 2] - K[1, 1] * (LAMP_TOP_M - cam_h) / 4.0 < r0
    assert K[1, 2] + K[1, 1] * cam_h / 10.0 > r1
    assert (r0, r1) == (18, 127)  # bench_frontcrop.py's band of the 400x225 JPEG
    # the same band at half the width: the rows above the horizon scale with the image, BELOW_PX stays
    H2, s0, s1 = band_geometry(K, 400, 225, cam_h, 200)
    assert H2 == 112 and abs(s0 - r0 / 2) <= 1 and abs(s1 - ((r1 - BELOW_PX) / 2 + BELOW_PX)) <= 1


def test_a_camera_whose_horizon_is_off_the_image_is_an_error_naming_it():
    K, cam_h = _front_calibration()
    bad = K.copy()
    bad[1, 2] = -500.0  # the principal point far above the image
    with pytest.raises(VLPError, match=r"CAM_FRONT: the front band has 0 rows of 225.*cy -500.0 px"):
        band_geometry(bad, 400, 225, cam_h, 400)


def _cfg(data, work, **model):
    from vlp.model import config as C

    return C.build("tiny", {"data": {"dataroot": str(data), "work": str(work), "train_split": "train", "val_split": "val"},
                            "model": {"front_band": True, "front_band_w": 160, **model}, "vlp": {"mode": "none"},
                            "train": {"max_steps": 2, "batch_size": 4}})


@pytest.fixture(scope="module")
def tables(synth_root, tmp_path_factory):
    from conftest import SYNTH_VERSION
    from data.tables import build_tables

    work = tmp_path_factory.mktemp("band_work")
    build_tables(synth_root, SYNTH_VERSION, work, progress=False, jobs=1)
    return synth_root, work


def test_the_dataset_gives_the_band_rows_of_the_front_jpeg(tables):
    from vlp.model.data import CAMERAS, DrivingDataset, collate
    from vlp.model.image_cache import decode_resized

    root, work = tables
    ds = DrivingDataset(_cfg(root, work), "train", verbose=False)
    H, r0, r1 = ds.band_geom
    K, cam_h = _front_calibration((160, 90))
    assert (H, r0, r1) == band_geometry(K, 160, 90, cam_h, 160)
    item = ds.items[3]
    full = decode_resized(item.files[CAMERAS.index("CAM_FRONT")], 90, 160)  # the JPEG at its own size
    band = ds[3]["front_band"]
    assert band.dtype == np.uint8 and band.shape == (3, r1 - r0, 160)
    np.testing.assert_array_equal(band, full[:, r0:r1])
    assert not np.array_equal(ds[3]["front_band"], ds[0]["front_band"])  # each sample its own frame
    batch = collate([ds[i] for i in range(4)])
    assert tuple(batch["front_band"].shape) == (4, 3, r1 - r0, 160)
    # without the option the dataset decodes no band
    from vlp.model import config as C

    plain = C.build("tiny", {"data": {"dataroot": str(root), "work": str(work)}, "vlp": {"mode": "none"}})
    assert "front_band" not in DrivingDataset(plain, "train", verbose=False)[0]


def _batch(cfg, root, work, n=4):
    from vlp.model.data import DrivingDataset, collate

    ds = DrivingDataset(cfg, "train", verbose=False)
    return collate([ds[i] for i in range(n)])


def test_the_plan_reads_the_band_and_the_blind_twins_do_not(tables):
    from vlp.model.model import DrivingModel, count_params

    root, work = tables
    batch = _batch(_cfg(root, work), root, work)
    other = dict(batch, front_band=batch["front_band"].flip(-1))

    def plans(model, b):
        model.eval()
        with torch.no_grad():
            return model(b)

    torch.manual_seed(0)
    seeing = DrivingModel(_cfg(root, work).model)
    out = plans(seeing, batch)
    assert out["band_feat"].shape == (4, 8)
    assert not torch.equal(out["traj"], plans(seeing, other)["traj"])  # the band reaches the waypoints
    torch.manual_seed(0)
    without = DrivingModel(_cfg(root, work, front_band=False).model)
    assert "band_feat" not in plans(without, batch)
    assert count_params(seeing) > count_params(without)
    # images=false: the same network and compute, the band zeroed with the images
    torch.manual_seed(0)
    zeroed = DrivingModel(_cfg(root, work, images=False).model)
    assert count_params(zeroed) == count_params(seeing)
    torch.testing.assert_close(plans(zeroed, batch)["traj"], plans(zeroed, other)["traj"], rtol=0, atol=0)
    # blind: no band branch at all, zero band features
    blind = DrivingModel(_cfg(root, work, blind=True).model)
    assert blind.front_band is None
    b = plans(blind, batch)
    assert torch.equal(b["band_feat"], torch.zeros(4, 8)) and torch.equal(b["traj"], plans(blind, other)["traj"])


def test_the_stop_target_trains_the_bands_path_and_the_run_plans_without_it(tables, tmp_path):
    from vlp.train.infer import predict
    from vlp.train.train import TrainModule, train

    root, work = tables
    cfg = _cfg(root, work)
    cfg.train.w_stop, cfg.train.w_plan, cfg.train.w_occ, cfg.train.w_depth = 1.0, 0.0, 0.0, 0.0  # the stop loss alone
    module = TrainModule(cfg, text_dim=0)
    assert module.stop.in_features == cfg.model.front_band_dim  # it reads the band, not the ego query
    module.train()
    batch = _batch(cfg, root, work)
    module(batch, None)["loss"].backward()
    band_grad = sum(p.grad.abs().sum().item() for p in module.model.front_band.parameters() if p.grad is not None)
    assert band_grad > 0
    bev_grad = [p.grad for p in module.model.bev_encoder.parameters()]
    assert all(g is None or not g.any() for g in bev_grad)  # the stop loss reaches the model through the band only
    cfg.train.w_plan, cfg.train.w_occ, cfg.train.max_steps = 1.0, 1.0, 3
    train(cfg, tmp_path / "run", progress=False)
    pred = predict(tmp_path / "run", "val", progress=False)  # built without the stop target, with the band
    assert len(pred["sample_token"]) == 80 and np.isfinite(pred["traj"]).all()


def test_the_band_options_are_checked():
    from vlp.model import config as C

    with pytest.raises(VLPError, match="model.front_band_dim"):
        C.build("tiny", {"model": {"front_band_dim": 0}})
    with pytest.raises(VLPError, match="model.front_band_w"):
        C.build("tiny", {"model": {"front_band_w": 8}})
