"""Packaging for two kinds of user (README "Install", docs/contracts.md "Packaging").

- The toolkit's wheel installs the package `vlp` only (with the presets as package data): no
  top-level `data`, `pipeline` or `cli`, which belong to the checkout; its `vlp` command runs the
  checkout's cli.py and says what to do when there is none.
- The core alone (`packaging/vlp-core`): a wheel of vlp/__init__.py + vlp/core/, numpy and torch,
  Python >= 3.8, installed into a clean venv (no system site-packages; torch and numpy reused
  from this environment by a .pth naming a folder of links to them alone) and run from outside the
  checkout: ALP + SLP forward and backward through `VLPHead` and the losses.
- With `VLP_PY38` naming a Python 3.8 whose site-packages hold torch < 2 and numpy
  (scripts/check_core_py38.sh makes one), the same on that interpreter, plus `vermin` there.
"""
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from test_integration_doc import LIDAR2EGO
from vlp.core.bank import TextBank
from vlp.core.bank_file import save_bank_file
from vlp.core.targets import BankTargets
from test_bank import LM, PROMPTS, write_cache

REPO = Path(__file__).resolve().parents[1]
PIP = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
SITE = Path(np.__file__).resolve().parents[1]  # this environment's site-packages (torch, numpy)
TORCH_RUNTIME = ("torch", "torchgen", "numpy", "numpy.libs", "typing_extensions.py", "sympy", "mpmath", "filelock",
                 "fsspec", "networkx", "jinja2", "markupsafe")  # `import torch` and its declared dependencies
NOT_OURS = ("data", "pipeline", "cli", "pyarrow", "duckdb", "transformers", "safetensors", "PIL")

HOST_CHECK = r"""
import importlib.util, json, sys
prefix, bank_path = sys.argv[1], sys.argv[2]
absent = {n: importlib.util.find_spec(n) is None for n in NOT_OURS}
import numpy as np, torch
import vlp
assert vlp.__file__.startswith(prefix), vlp.__file__
resolved = [getattr(vlp, n) for n in vlp.__all__]  # every public name, from the core alone
exported = sorted(m for m in sys.modules if m == "vlp" or m.startswith("vlp."))
torch.manual_seed(0)
layout = vlp.BEVFormerLayout(pc_range=(-15.0, -30.0, -2.0, 15.0, 30.0, 2.0), bev_h=40, bev_w=20)
head = vlp.VLPHead(bank_path, layout, bev_dim=16)
targets = [head.targets(t) for t in ("s0", "s1")]
bev = torch.randn(2, 40 * 20, 16, requires_grad=True)  # VAD's bev_embed (B, H*W, C)
ego = torch.randn(2, 1, 32, requires_grad=True)
out = head(bev, ego, targets)
(out["loss_alp"] + out["loss_slp"]).backward()
bank = head.bank
rows = torch.as_tensor(bank.rows(["alp/ego/full/s1", "alp/fg/full/a1"]))
alp = vlp.ALPLoss(text_dim=bank.dim, bev_dim=16, gather=True)
slp = vlp.SLPLoss(text_dim=bank.dim, query_dim=16, gather=True)
masks = torch.as_tensor(head.masks(np.r_[vlp.ego_box(), [[10.0, 2.0, 4.5, 1.9, 0.1]]], "ego", np.array(LIDAR2EGO)))
bev2 = torch.randn(1, 16, 40, 20, requires_grad=True)
la = alp(bev2, masks, torch.zeros(2, dtype=torch.long), bank.emb[rows].float(), rows)
ls = slp(torch.randn(2, 16, requires_grad=True), bank.emb[rows].float(), rows)
(la["loss_alp"] + ls["loss_slp"]).backward()
print(json.dumps({"python": sys.version.split()[0], "torch": torch.__version__, "numpy": np.__version__,
                  "absent": absent, "exported": exported, "alp_n": out["alp_n"].item(), "slp_n": out["slp_n"].item(),
                  "loss_alp": out["loss_alp"].item(), "loss_slp": out["loss_slp"].item(),
                  "grad": float(bev.grad.abs().sum()), "raw_grad": float(bev2.grad.abs().sum()),
                  "emb_dtype": str(head.emb.dtype), "state": sorted(head.state_dict())[:2],
                  "modules": sorted({m.split(".")[0] for m in sys.modules} & set(NOT_OURS))}))
""".replace("NOT_OURS", repr(NOT_OURS)).replace("LIDAR2EGO", repr(LIDAR2EGO))


def run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, **kw)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


def clean_venv(path: Path, python=sys.executable) -> Path:
    """`python -m venv --without-pip` (no system site-packages): packages go in with this pip's --python."""
    run([python, "-m", "venv", "--without-pip", str(path)])
    return path / "bin" / "python"


def venv_site(py: Path) -> Path:
    return Path(run([str(py), "-I", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())


@pytest.fixture(scope="module")
def bank_path(tmp_path_factory):
    d = tmp_path_factory.mktemp("pkg-bank")
    work = write_cache(d / "work", {**PROMPTS, "alp/ego/full/s0": "the ego car of s0", "slp/ego/full/s0": "plan of s0",
                                    "alp/fg/full/a0": "a car"})
    targets = BankTargets(["s0", "s1"], [LIDAR2EGO, LIDAR2EGO], [0, 1], ["alp/fg/full/a0", "alp/fg/full/a1"], ["car", "car"],
                          [[10.0, 2.0, 0.5, 4.5, 1.9, 1.6, 0.1], [-8.0, -3.0, 0.5, 4.5, 1.9, 1.6, 3.0]], [1], ["alp/lane/full/s1/e1"],
                          ["lane_divider"], [np.array([[-20.0, 1.8], [25.0, 2.5]])], (-29.06, 30.94), (-15.0, 15.0))
    path = d / "bank.safetensors"
    save_bank_file(TextBank.load(work, LM, progress=False), path, {"lm": LM, "variant": "full", "split": "all"}, targets=targets)
    return path


@pytest.fixture(scope="module")
def core_wheel(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("core-wheel")
    run([*PIP, "wheel", "--no-deps", "--no-index", "-w", str(d), str(REPO / "packaging" / "vlp-core")])  # build isolation on
    (wheel,) = d.glob("vlp_core-*-py3-none-any.whl")
    return wheel


# ---------------------------------------------------------------------- the toolkit's wheel
@pytest.fixture(scope="module")
def toolkit_wheel(tmp_path_factory) -> Path:
    """The toolkit's wheel, built from a copy of the checkout (the build writes build/ and egg-info)."""
    d = tmp_path_factory.mktemp("toolkit")
    src = d / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in ("vlp", "data", "pipeline"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md", "cli.py"):
        shutil.copy(REPO / name, src / name)
    run([*PIP, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(d / "dist"), str(src)])
    (wheel,) = (d / "dist").glob("vlp_toolkit-*.whl")
    return wheel


def test_the_toolkit_wheel_installs_vlp_alone_with_its_presets(toolkit_wheel):
    names = zipfile.ZipFile(toolkit_wheel).namelist()
    dist, version = toolkit_wheel.name.split("-")[:2]
    assert {n.split("/")[0] for n in names} == {"vlp", f"{dist}-{version}.dist-info"}  # no data, pipeline, cli
    presets = sorted(p.name for p in (REPO / "vlp" / "model" / "presets").glob("*.json"))
    assert sorted(n.rsplit("/", 1)[1] for n in names if n.startswith("vlp/model/presets/")) == presets
    entry = zipfile.ZipFile(toolkit_wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "vlp = vlp.cli.entry:main" in entry


def test_a_non_editable_install_finds_the_presets_hides_no_host_package_and_says_where_the_cli_is(toolkit_wheel, tmp_path):
    py = clean_venv(tmp_path / "venv")
    run([*PIP, "--python", str(py), "install", "--no-deps", "--no-index", str(toolkit_wheel)])
    host = tmp_path / "host"
    (host / "data").mkdir(parents=True)
    (host / "data" / "__init__.py").write_text("WHO = 'the host'\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = run([str(py), "-c", "import json, data, importlib.util; from vlp.model.config import PRESET_DIR, load_preset; "
               "print(json.dumps({'who': data.WHO, 'tiny': bool(load_preset('tiny')), 'dir': str(PRESET_DIR), "
               "'pipeline': importlib.util.find_spec('pipeline') is None, 'cli': importlib.util.find_spec('cli') is None}))"],
              cwd=host, env=env)
    got = json.loads(out.stdout)
    assert got["who"] == "the host" and got["tiny"] and got["pipeline"] and got["cli"]  # ours neither hides nor is there
    assert got["dir"].startswith(str(venv_site(py)))
    r = subprocess.run([str(py.parent / "vlp"), "synth", "--out", str(tmp_path / "x")], capture_output=True, text=True,
                       cwd=host, env=env, timeout=120)
    assert r.returncode == 2 and "runs a checkout's cli.py" in r.stderr and "pip install -e" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_an_editable_install_runs_the_checkouts_cli_and_puts_no_data_package_on_the_path(tmp_path):
    py = clean_venv(tmp_path / "venv")
    # what `pip install -e .` does (PEP 660), the build run here (offline; setuptools is in this environment)
    hook = f"from setuptools import build_meta as b; print(b.build_editable({str(tmp_path / 'dist')!r}))"
    (tmp_path / "dist").mkdir()
    wheel = run([sys.executable, "-c", hook], cwd=REPO).stdout.strip().splitlines()[-1]
    run([*PIP, "--python", str(py), "install", "--no-deps", "--no-index", str(tmp_path / "dist" / wheel)])
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = run([str(py), "-I", "-c", "import importlib.util as u, json, vlp; print(json.dumps({'vlp': vlp.__file__, "
               "'data': u.find_spec('data') is None, 'pipeline': u.find_spec('pipeline') is None}))"], cwd=tmp_path, env=env)
    got = json.loads(out.stdout)
    assert got == {"vlp": str(REPO / "vlp" / "__init__.py"), "data": True, "pipeline": True}
    r = run([str(py.parent / "vlp"), "--help"], cwd=tmp_path, env=env)
    assert "build-prompts" in r.stdout and "export-bank" in r.stdout


def test_a_host_data_package_first_on_the_path_gets_a_clear_error_not_a_missing_command(tmp_path):
    host = tmp_path / "host"
    (host / "data").mkdir(parents=True)
    (host / "data" / "__init__.py").write_text("")
    code = f"import sys; sys.path[:0] = [{str(host)!r}, {str(REPO)!r}]; import cli; sys.exit(cli.main(['synth', '--help']))"
    r = subprocess.run([sys.executable, "-I", "-S", "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "not available" not in r.stderr
    assert f"the 'data' package imported from {host / 'data'}" in r.stderr and str(REPO / "cli.py") in r.stderr


# ---------------------------------------------------------------------- the core alone
def test_the_core_wheel_holds_vlp_core_alone_and_asks_for_numpy_and_torch_only(core_wheel):
    z = zipfile.ZipFile(core_wheel)
    mine = ["vlp/__init__.py"] + sorted(f"vlp/core/{p.name}" for p in (REPO / "vlp" / "core").glob("*.py"))
    assert sorted(n for n in z.namelist() if not n.startswith("vlp_core-")) == sorted(mine)
    for name in mine:
        assert z.read(name) == (REPO / name).read_bytes()
    meta = z.read(next(n for n in z.namelist() if n.endswith("/METADATA"))).decode().splitlines()
    assert "Name: vlp-core" in meta and "Requires-Python: >=3.8" in meta
    assert sorted(l.split(": ", 1)[1].split(">=")[0] for l in meta if l.startswith("Requires-Dist")) == ["numpy", "torch"]


def torch_link_dir(d: Path, site: Path) -> Path:
    """A folder holding links to torch, numpy and torch's own dependencies of `site`, nothing else."""
    d.mkdir(parents=True)
    for name in TORCH_RUNTIME:
        if (site / name).exists():
            (d / name).symlink_to(site / name)
    return d


def host_check(py: Path, bank: Path, cwd: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = run([str(py), "-I", "-c", HOST_CHECK, str(py.parents[1]), str(bank)], cwd=cwd, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_core_installs_into_a_clean_venv_and_trains_from_outside_the_checkout(core_wheel, bank_path, tmp_path):
    py = clean_venv(tmp_path / "venv")
    (venv_site(py) / "reuse-torch.pth").write_text(str(torch_link_dir(tmp_path / "torch-only", SITE)) + "\n")
    run([*PIP, "--python", str(py), "install", "--no-deps", "--no-index", str(core_wheel)])
    got = host_check(py, bank_path, tmp_path)
    assert all(got["absent"].values()), got["absent"]  # no data, pipeline, cli, pyarrow, ... in that venv
    assert got["modules"] == [] and got["emb_dtype"] == "torch.float16" and got["state"][0].startswith("alp.")
    assert {"vlp.core.head", "vlp.core.targets", "vlp.core.losses"} <= set(got["exported"])  # every public name resolved
    assert all(m == "vlp" or m.startswith("vlp.core") for m in got["exported"]), got["exported"]
    assert got["alp_n"] == 1 + 1 + 1 + 1 + 1 and got["slp_n"] == 2  # s0: ego, a0; s1: ego, a1, e1
    assert got["loss_alp"] > 0 and got["grad"] > 0 and got["raw_grad"] > 0


PY38 = os.environ.get("VLP_PY38")


@pytest.mark.skipif(not PY38, reason="VLP_PY38 (a Python 3.8 with torch < 2 and numpy; scripts/check_core_py38.sh) not set")
def test_the_core_runs_on_python_38_and_an_old_torch(core_wheel, bank_path, tmp_path):
    base = Path(PY38)
    py = clean_venv(tmp_path / "venv38", python=str(base))
    (venv_site(py) / "reuse-torch.pth").write_text(str(venv_site(base)) + "\n")  # that environment holds torch, numpy only
    run([*PIP, "--python", str(py), "install", "--no-deps", "--no-index", str(core_wheel)])
    got = host_check(py, bank_path, tmp_path)
    assert got["python"].startswith("3.8.") and int(got["torch"].split(".")[0]) < 2
    assert all(got["absent"].values()) and got["alp_n"] == 5 and got["slp_n"] == 2 and got["grad"] > 0
    vermin = shutil.which("vermin", path=str(base.parent))  # PyPI's vermin, installed beside that Python
    if vermin:  # the minimum Python of every core file (annotations unevaluated: `from __future__ import annotations`)
        r = subprocess.run([vermin, "--no-tips", "--violations", "-t=3.8-", str(REPO / "vlp" / "__init__.py"),
                            str(REPO / "vlp" / "core")], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0 and "Minimum required versions: 3.8" in r.stdout, r.stdout + r.stderr
