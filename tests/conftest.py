"""Shared fixtures: tiny synthetic nuScenes-format datasets, generated once per test session.

- `synth_root`: 4 scenes (2 per city: boston-seaport, singapore-onenorth), camera JPEGs at
  160x90 and LIDAR_TOP point clouds, seed 0, version `v1.0-synth`. Returns the dataroot (pathlib.Path).
- `synth_root_noimg`: the same 4 scenes without images or lidar (tables, maps, splits only).

Each scene is 20 s with 40 keyframes at 2 Hz; `vlp_splits.json` puts one scene per city in
train and one in val. Treat the folders as read-only: copy them before changing anything.
"""
from __future__ import annotations

import pytest

SYNTH_VERSION = "v1.0-synth"


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    from data.synth import generate

    root = tmp_path_factory.mktemp("synth_img")
    generate(root, scenes=4, seed=0, images=True, image_size=(160, 90), version=SYNTH_VERSION, progress=False)
    return root


@pytest.fixture(scope="session")
def synth_root_noimg(tmp_path_factory):
    from data.synth import generate

    root = tmp_path_factory.mktemp("synth_noimg")
    generate(root, scenes=4, seed=0, images=False, version=SYNTH_VERSION, progress=False)
    return root


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models gain nothing from a second thread, and a busy 2-core machine makes two spin-wait.
    Use with `pytestmark = pytest.mark.usefixtures("one_thread")`."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
