"""PEP 517 build backend of `vlp-core`: a pure-Python wheel of vlp/__init__.py + vlp/core/*.py.

Standard library only, Python >= 3.8, so `pip install packaging/vlp-core` works offline and in a
host's old environment. The files come from the checkout (`../../vlp`) or, in an sdist, from the
sdist's own `vlp/`. The wheel is reproducible (fixed timestamps, sorted entries). Also a script:
`python packaging/vlp-core/build_core.py DIR` writes the wheel into DIR (for a pip older than 21.3,
which copies the folder away from the checkout before building: install that wheel instead).
"""
import base64
import hashlib
import io
import os
import re
import sys
import tarfile
import zipfile
from pathlib import Path

NAME = "vlp-core"
DIST = "vlp_core"
SUMMARY = "VLP's importable core (ALP / SLP losses, the text bank file, BEV grids and host layouts): numpy + torch only"
REQUIRES_PYTHON = ">=3.8"
REQUIRES = ("numpy>=1.19", "torch>=1.9")  # the range the core is checked against: docs/contracts.md "Packaging"
HERE = Path(__file__).resolve().parent
EPOCH = (1980, 1, 1, 0, 0, 0)


def _source_root() -> Path:
    for root in (HERE, HERE.parent.parent):  # an sdist holds vlp/ itself; the checkout two folders up
        if (root / "vlp" / "core" / "__init__.py").is_file():
            return root
    raise RuntimeError(f"vlp-core: no vlp/core/ beside {HERE} or two folders up: build from a checkout of the VLP "
                       f"toolkit (pip >= 21.3 builds the folder in place), or run `python {HERE / 'build_core.py'} DIR` "
                       f"there and install the wheel it writes")


def version() -> str:
    for path in (HERE / "PKG-INFO", HERE.parent.parent / "pyproject.toml"):
        if path.is_file():
            m = re.search(r'^(?:version = "|Version: )([^"\n]+)"?$', path.read_text(), flags=re.M)
            if m:
                return m.group(1)
    raise RuntimeError(f"vlp-core: no version in {HERE.parent.parent / 'pyproject.toml'}")


def files() -> list:
    """(path in the wheel, file) of vlp/__init__.py and every vlp/core/*.py, sorted."""
    root = _source_root()
    out = [("vlp/__init__.py", root / "vlp" / "__init__.py")]
    out += [(f"vlp/core/{p.name}", p) for p in sorted((root / "vlp" / "core").glob("*.py"))]
    return out


def metadata() -> str:
    lines = ["Metadata-Version: 2.1", f"Name: {NAME}", f"Version: {version()}", f"Summary: {SUMMARY}",
             f"Requires-Python: {REQUIRES_PYTHON}"] + [f"Requires-Dist: {r}" for r in REQUIRES]
    return "\n".join(lines) + "\n"


def _wheel_name() -> str:
    return f"{DIST}-{version()}-py3-none-any.whl"


def _record_line(name: str, data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"{name},sha256={digest},{len(data)}"


def build_wheel(wheel_directory, config_settings=None, metadata_directory=None) -> str:
    info = f"{DIST}-{version()}.dist-info"
    entries = [(name, path.read_bytes()) for name, path in files()]
    entries += [(f"{info}/METADATA", metadata().encode()),
                (f"{info}/WHEEL", b"Wheel-Version: 1.0\nGenerator: vlp-core build_core\nRoot-Is-Purelib: true\nTag: py3-none-any\n"),
                (f"{info}/top_level.txt", b"vlp\n")]
    record = "\n".join([_record_line(n, d) for n, d in entries] + [f"{info}/RECORD,,"]) + "\n"
    entries.append((f"{info}/RECORD", record.encode()))
    out = Path(wheel_directory) / _wheel_name()
    tmp = out.with_name(out.name + f".tmp-{os.getpid()}")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, data in entries:
            zi = zipfile.ZipInfo(name, EPOCH)
            zi.external_attr = 0o644 << 16
            zi.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(zi, data)
    os.replace(tmp, out)
    return out.name


def build_sdist(sdist_directory, config_settings=None) -> str:
    base = f"{DIST}-{version()}"
    members = [("pyproject.toml", (HERE / "pyproject.toml").read_bytes()), ("build_core.py", (HERE / "build_core.py").read_bytes()),
               ("PKG-INFO", metadata().encode())] + [(name, path.read_bytes()) for name, path in files()]
    out = Path(sdist_directory) / f"{base}.tar.gz"
    tmp = out.with_name(out.name + f".tmp-{os.getpid()}")
    with tarfile.open(tmp, "w:gz", format=tarfile.PAX_FORMAT) as tar:
        for name, data in members:
            ti = tarfile.TarInfo(f"{base}/{name}")
            ti.size, ti.mode, ti.mtime = len(data), 0o644, 0
            tar.addfile(ti, io.BytesIO(data))
    os.replace(tmp, out)
    return out.name


def get_requires_for_build_wheel(config_settings=None) -> list:
    return []


def get_requires_for_build_sdist(config_settings=None) -> list:
    return []


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(f"usage: python {sys.argv[0]} DIR  (writes {_wheel_name()} into DIR)")
    Path(sys.argv[1]).mkdir(parents=True, exist_ok=True)
    print(Path(sys.argv[1]) / build_wheel(sys.argv[1]))
