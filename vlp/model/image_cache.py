"""Decoded camera images, cached once on disk: `WORK/cache/images/<H>x<W>-v<FORMAT>/`.

Every run used to decode and resize the same JPEGs (6 per sample, every epoch without the
in-memory cache, once per run with it, in every DataLoader worker). This cache decodes each
image once per target size and stores it as uint8 `(3, H, W)` rows of `.npy` shards that every
run and every DataLoader worker memory-maps (the OS page cache shares them between processes).

Layout and contracts (the embedding cache's rules, `pipeline/cache.py`):
- Content-addressed: an image's key is the sha256 of its file bytes (first 32 hex digits), so a
  renamed or copied dataset reuses its rows and a changed file gets a new row. The folder name
  holds everything else the pixels depend on: the target size and `FORMAT` (bumped whenever the
  decode/resize code changes). A stat index (`files.json`: path -> size, mtime_ns, key) only
  spares re-hashing unchanged files; the key itself never depends on file times.
- `part-NNNNN.npy` shards are written to a temp name and `os.replace`d, then committed in
  `manifest.json` (atomic, written last, under an exclusive `flock`): a killed build leaves
  nothing that looks complete; a rerun decodes only what no committed shard holds. Runs side by
  side (`experiment --jobs 2`) wait for each other's build, then share the shards.
- Integrity: the manifest records each shard's byte size and sha256, and each image's CRC32
  (`crc32`, one per row). Opening checks the size and the array header; every read of an image
  (`get`) checks that image's CRC32 (about 23 us per 144x256 image, 5 GB/s), so a byte changed on
  disk at any time, also at the same size and mtime, is refused with the shard, row and the
  command that repairs it. It is refused rather than decoded again from its JPEG: a row holds no
  file name (rows are content-addressed), and a changed byte in a cache that is only ever written
  once means the disk is failing. A shard committed before per-image CRCs (no `crc32`) is hashed
  in full (sha256) when a process opens it, with a warning, and its CRCs taken from those bytes.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import zlib
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from vlp.core.manifest import read_manifest, write_manifest
from vlp.core.fileio import atomic_path, sha256_file, write_json_atomic
from vlp.core.log import get_logger, progress as progress_bar

FORMAT = 1  # bump when decode_resized changes the pixels it returns
SHARD_ROWS = 2048  # images per shard (at 144x256: 226 MB)


def decode_resized(path: str, image_h: int, image_w: int) -> np.ndarray:
    """One camera image as uint8 (3, H, W): JPEG draft-mode decode at a reduced scale, then bilinear resize."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.draft("RGB", (image_w, image_h))  # JPEG: decode at a reduced scale (fast)
            im = im.convert("RGB").resize((image_w, image_h), Image.BILINEAR)
            return np.asarray(im).transpose(2, 0, 1)
    except OSError as e:
        raise VLPError(f"cannot read image file {path}: {e}") from None


def file_key(path: str) -> str:
    """An image's cache key: the first 32 hex digits of the sha256 of its file bytes."""
    try:
        return sha256_file(path)[:32]
    except OSError as e:
        raise VLPError(f"cannot read image file {path}: {e}") from None


class ImageCache:
    """The cache for one target size. `rows(files)` builds what is missing and returns global row ids;
    `get(rows)` reads them (memory-mapped)."""

    def __init__(self, work: str | os.PathLike, image_h: int, image_w: int):
        self.image_h, self.image_w = int(image_h), int(image_w)
        self.root = Path(work) / "cache" / "images" / f"{self.image_h}x{self.image_w}-v{FORMAT}"
        self._maps: list[np.ndarray] | None = None
        self._crcs: list[np.ndarray] | None = None  # per shard: (rows,) uint32 CRC32 of each image's bytes
        self._offsets: np.ndarray | None = None

    # ------------------------------------------------------------------ manifest
    def read_manifest(self) -> dict:
        path = self.root / "manifest.json"
        m = read_manifest(path, "images", FORMAT, f"delete {self.root} to rebuild it", required=False)
        if m is None:
            return {"format": FORMAT, "image_h": self.image_h, "image_w": self.image_w, "shards": []}
        if (m.get("image_h"), m.get("image_w")) != (self.image_h, self.image_w):
            raise VLPError(f"image cache manifest {path} is for another size; delete {self.root} to rebuild it")
        return m

    @contextlib.contextmanager
    def _lock(self):
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / "lock", "a+") as f:
            fcntl.flock(f, fcntl.LOCK_EX)  # released when the file closes (also on kill)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def _key_index(self) -> dict:
        """{key: global row} over the committed shards, in manifest order."""
        out, at = {}, 0
        for s in self.read_manifest()["shards"]:
            for k in s["keys"]:
                out.setdefault(k, at)
                at += 1
        return out

    # ------------------------------------------------------------------ keys
    def keys_of(self, files: list[str]) -> list[str]:
        """Content keys of `files`, re-hashing only files whose (size, mtime_ns) changed since the last run."""
        index_path = self.root.parent / "files.json"
        try:
            index = json.loads(index_path.read_text()) if index_path.exists() else {}
        except (OSError, json.JSONDecodeError):
            index = {}  # only a speed-up: rebuilt below
        keys, changed = [], False
        for f in files:
            try:
                st = os.stat(f)
            except OSError as e:
                raise VLPError(f"cannot read image file {f}: {e}") from None
            ap = os.path.abspath(f)
            hit = index.get(ap)
            if hit is not None and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
                keys.append(hit[2])
                continue
            k = file_key(f)
            index[ap] = [st.st_size, st.st_mtime_ns, k]
            keys.append(k)
            changed = True
        if changed:
            write_json_atomic(index_path, index, indent=None)
        return keys

    # ------------------------------------------------------------------ build
    def rows(self, files: list[str], progress: bool = False) -> np.ndarray:
        """Global rows (len(files),) of the images, decoding and committing those no shard holds yet."""
        self.root.mkdir(parents=True, exist_ok=True)
        keys = self.keys_of(files)
        have = self._key_index()
        if any(k not in have for k in keys):
            with self._lock():  # another run may have built them meanwhile: look again under the lock
                have = self._key_index()
                todo: dict[str, str] = {}
                for k, f in zip(keys, files):
                    if k not in have and k not in todo:
                        todo[k] = f
                if todo:
                    self._build(list(todo.items()), progress)
                have = self._key_index()
            self._maps = None  # new shards: reopen
        return np.array([have[k] for k in keys], dtype=np.int64)

    def _build(self, todo: list[tuple[str, str]], progress: bool) -> None:
        bar = progress_bar(total=len(todo), desc=f"image cache {self.image_h}x{self.image_w}", unit="img",
                           disable=not progress, mininterval=2.0)
        try:
            for start in range(0, len(todo), SHARD_ROWS):
                chunk = todo[start:start + SHARD_ROWS]
                arr = np.empty((len(chunk), 3, self.image_h, self.image_w), np.uint8)
                for i, (_, f) in enumerate(chunk):
                    arr[i] = decode_resized(f, self.image_h, self.image_w)
                    bar.update(1)
                self._commit(arr, [k for k, _ in chunk])
        finally:
            bar.close()

    def _commit(self, arr: np.ndarray, keys: list[str]) -> None:
        m = self.read_manifest()
        n = 1 + max((int(s["file"][5:10]) for s in m["shards"]), default=-1)
        name = f"part-{n:05d}.npy"
        path = self.root / name
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, arr, allow_pickle=False)
        crcs = [zlib.crc32(a) for a in arr]  # each image's bytes, checked at every read
        m["shards"].append({"file": name, "rows": len(keys), "bytes": path.stat().st_size, "sha256": sha256_file(path),
                            "keys": keys, "crc32": crcs})
        write_manifest(self.root / "manifest.json", m, "images", indent=None)  # the commit marker, last

    # ------------------------------------------------------------------ read
    def _fix(self) -> str:
        return f"delete {self.root} and rerun to rebuild the image cache (or set data.image_cache=false)"

    def _open(self) -> None:
        shards = self.read_manifest()["shards"]
        maps, crcs, sizes = [], [], []
        fix = self._fix()
        for s in shards:
            path = self.root / s["file"]
            try:
                st = path.stat()
            except OSError:
                raise VLPError(f"image cache shard {path} is listed in the manifest but missing; {fix}") from None
            if st.st_size != s["bytes"]:
                raise VLPError(f"image cache shard {path} has {st.st_size} bytes, the manifest says {s['bytes']}; {fix}")
            try:
                a = np.load(path, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError) as e:
                raise VLPError(f"image cache shard {path}: unreadable array header ({e}); {fix}") from None
            if a.shape != (s["rows"], 3, self.image_h, self.image_w) or a.dtype != np.uint8:
                raise VLPError(f"image cache shard {path} holds {a.dtype}{a.shape}, not {s['rows']} uint8 images; {fix}")
            crc = s.get("crc32")
            if crc is None:  # committed before per-image CRCs: the whole shard's sha256, then CRCs from those bytes
                get_logger(__name__).warning(f"image cache shard {path} has no per-image CRCs (written by an older "
                                             f"version): hashing it in full at each start; {fix} to give it CRCs")
                if sha256_file(path) != s["sha256"]:
                    raise VLPError(f"image cache shard {path} does not match its sha256 in the manifest (corrupt); {fix}")
                crc = [zlib.crc32(x) for x in a]
            if not isinstance(crc, list) or len(crc) != s["rows"]:
                raise VLPError(f"image cache manifest {self.root / 'manifest.json'}: shard {s['file']} lists "
                               f"{len(crc) if isinstance(crc, list) else crc!r} CRCs for {s['rows']} images; {fix}")
            maps.append(a)
            crcs.append(np.asarray(crc, dtype=np.uint32))
            sizes.append(s["rows"])
        self._maps, self._crcs = maps, crcs
        self._offsets = np.r_[0, np.cumsum(sizes)].astype(np.int64)

    def get(self, rows) -> np.ndarray:
        """uint8 (len(rows), 3, H, W) copies of the cached images, each checked against its CRC32."""
        if self._maps is None:
            self._open()
        rows = np.asarray(rows, dtype=np.int64)
        shard = np.searchsorted(self._offsets, rows, side="right") - 1
        out = np.empty((len(rows), 3, self.image_h, self.image_w), np.uint8)
        for i, (s, r) in enumerate(zip(shard, rows)):
            j = r - self._offsets[s]
            out[i] = self._maps[s][j]
            if zlib.crc32(out[i]) != self._crcs[s][j]:
                name = self.read_manifest()["shards"][s]["file"]
                raise VLPError(f"image cache shard {self.root / name}: image {int(j)} (row {int(r)}) does not match "
                               f"its CRC32 in the manifest (bytes changed on disk); {self._fix()}")
        return out

    def __getstate__(self):  # DataLoader workers reopen the memory maps themselves
        d = dict(self.__dict__)
        d["_maps"] = d["_crcs"] = None
        return d
