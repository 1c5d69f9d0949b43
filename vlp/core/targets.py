"""The host's ground truth in the bank file: each sample's prompted agents and lane elements.

`cli.py export-bank --targets` writes them beside the embeddings (bank file format 3), so a host
(VAD, UniAD) looks a sample's ALP targets up by its nuScenes sample token from the bank file
alone: no tables, no annotation tokens in its own infos, no range or class filter of its own to
agree with ours. What is stored (numpy arrays, one row per prompted thing, sorted by sample):

- per sample `s`: its token and `lidar2ego (4, 4)` (its LIDAR_TOP calibration, lidar -> ego);
- per agent (every foreground object with an ALP prompt): its prompt key
  (`alp/fg/<variant>/<annotation_token>`), its detection label and its box
  `(x, y, z, l, w, h, yaw)` in the sample's **ego frame** (x forward, y left, z up, metres; yaw
  counter-clockwise from x, radians): `FRAME`, `BOX_FIELDS`;
- per lane element: its prompt key (`alp/lane/<variant>/<sample_token>/<element_token>`), its kind
  and its polyline `(K, 2)` in the ego frame (a ped crossing's is its closed outline).

The metadata (`targets` in the bank's provenance) names the frame and the box fields, the label
and kind vocabularies and the range the tables were built with (`x_range`, `y_range`, ego frame):
only agents inside it have prompts, so a host grid should cover exactly that range
(`vlp.core.head.VLPHead` checks it). numpy only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlp.core.errors import VLPError

FRAME = "ego"  # the frame of every box and polyline stored here
BOX_FIELDS = ("x", "y", "z", "l", "w", "h", "yaw")
PREFIX = "tgt_"  # the bank file's arrays of the targets: tgt_<name>
STRING_LISTS = ("sample", "agent_key", "lane_key")  # stored as <name>_offsets (n + 1,) int64 + <name>_bytes (UTF-8)


def encode_strings(values) -> tuple[np.ndarray, np.ndarray]:
    """A list of str -> `(offsets (n + 1,) int64, bytes (total,) uint8)`, the UTF-8 bytes concatenated."""
    enc = [str(v).encode("utf-8") for v in values]
    offsets = np.zeros(len(enc) + 1, dtype=np.int64)
    np.cumsum([len(b) for b in enc], out=offsets[1:])
    return offsets, np.frombuffer(b"".join(enc), dtype=np.uint8).copy()


def decode_strings(offsets: np.ndarray, blob: np.ndarray, what: str) -> list[str]:
    """`encode_strings`' inverse; a VLPError naming `what` when the offsets do not index the bytes."""
    offsets = np.asarray(offsets)
    if offsets.ndim != 1 or len(offsets) < 1 or offsets[0] != 0 or offsets[-1] != len(blob) or (np.diff(offsets) < 0).any():
        raise VLPError(f"{what}: offsets do not index the bytes")
    data = np.asarray(blob, dtype=np.uint8).tobytes()
    try:
        return [data[a:b].decode("utf-8") for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist())]
    except UnicodeDecodeError:
        raise VLPError(f"{what}: not UTF-8") from None


@dataclass(frozen=True)
class SampleGT:
    """One sample's prompted ground truth, as the bank file holds it (ego frame)."""

    sample_token: str
    lidar2ego: np.ndarray | None  # (4, 4) LIDAR_TOP -> ego; None when the tables had none
    agent_keys: list  # (A,) prompt keys alp/fg/<variant>/<annotation_token>
    labels: list  # (A,) detection labels
    boxes: np.ndarray  # (A, 7) x y z l w h yaw, ego frame
    lane_keys: list  # (L,) prompt keys alp/lane/<variant>/<sample_token>/<element_token>
    lane_kinds: list  # (L,) lane_divider | road_divider | ped_crossing | boundary
    lanes: list  # (L,) polylines (K, 2), ego frame


class BankTargets:
    """Every sample's `SampleGT` of one bank file; `sample(token)` looks one up."""

    def __init__(self, samples, lidar2ego, agent_sample, agent_keys, agent_labels, boxes, lane_sample, lane_keys,
                 lane_kinds, lane_points, x_range, y_range, source=None):
        """samples (S,) tokens; lidar2ego (S, 4, 4) (NaN where unknown); agent_sample (A,) indices into
        samples; agent_keys (A,); agent_labels (A,) str; boxes (A, 7) ego frame; lane_sample (L,);
        lane_keys (L,); lane_kinds (L,) str; lane_points: L arrays (K, 2) ego frame; x_range, y_range:
        the tables' range (ego frame)."""
        self.source = source
        self.samples = [str(s) for s in samples]
        self.lidar2ego = np.asarray(lidar2ego, dtype=np.float64).reshape(len(self.samples), 4, 4)
        self.x_range = tuple(float(v) for v in x_range)
        self.y_range = tuple(float(v) for v in y_range)
        agent_sample = np.asarray(agent_sample, dtype=np.int64).reshape(-1)
        lane_sample = np.asarray(lane_sample, dtype=np.int64).reshape(-1)
        a_order = np.argsort(agent_sample, kind="stable")  # grouped by sample
        l_order = np.argsort(lane_sample, kind="stable")
        self.agent_sample = agent_sample[a_order]
        self.agent_keys = [str(agent_keys[i]) for i in a_order]
        self.agent_labels = [str(agent_labels[i]) for i in a_order]
        self.boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, len(BOX_FIELDS))[a_order]
        self.lane_sample = lane_sample[l_order]
        self.lane_keys = [str(lane_keys[i]) for i in l_order]
        self.lane_kinds = [str(lane_kinds[i]) for i in l_order]
        self.lane_points = [np.asarray(lane_points[i], dtype=np.float64).reshape(-1, 2) for i in l_order]
        n = len(self.samples)
        for name, idx, keys in (("agent", self.agent_sample, self.agent_keys), ("lane", self.lane_sample, self.lane_keys)):
            if len(idx) != len(keys) or (len(idx) and (idx.min() < 0 or idx.max() >= n)):
                raise VLPError(f"{self._where()}: {len(keys)} {name} keys, {len(idx)} {name} sample indices in [0, {n})")
        if len(self.boxes) != len(self.agent_keys) or len(self.agent_labels) != len(self.agent_keys):
            raise VLPError(f"{self._where()}: {len(self.agent_keys)} agents, {len(self.boxes)} boxes, {len(self.agent_labels)} labels")
        if len(self.lane_points) != len(self.lane_keys) or len(self.lane_kinds) != len(self.lane_keys):
            raise VLPError(f"{self._where()}: {len(self.lane_keys)} lanes, {len(self.lane_points)} polylines, {len(self.lane_kinds)} kinds")
        self._index = {t: i for i, t in enumerate(self.samples)}
        if len(self._index) != n:
            raise VLPError(f"{self._where()}: sample tokens are not unique")
        self._a = np.searchsorted(self.agent_sample, np.arange(n + 1))  # (S + 1,) agent slice of each sample
        self._l = np.searchsorted(self.lane_sample, np.arange(n + 1))

    def _where(self) -> str:
        return f"{self.source or 'bank targets'}"

    def __len__(self) -> int:
        return len(self.samples)

    def __contains__(self, token) -> bool:
        return token in self._index

    def __repr__(self) -> str:
        return (f"BankTargets(samples={len(self.samples)}, agents={len(self.agent_keys)}, lanes={len(self.lane_keys)}, "
                f"frame={FRAME!r}, x_range={self.x_range}, y_range={self.y_range})")

    def sample(self, token: str) -> SampleGT:
        """The prompted agents and lane elements of one sample; a VLPError naming the token and the file
        when the bank holds no such sample (another split's bank, or a sample without prompts)."""
        i = self._index.get(token)
        if i is None:
            raise VLPError(f"{self._where()}: no sample {token!r} among the {len(self.samples)} samples of this bank's "
                           f"targets (another split's bank?); export the split you train on with: "
                           f"python cli.py export-bank --work WORK --lm LM --split SPLIT --targets --out FILE")
        a0, a1, l0, l1 = self._a[i], self._a[i + 1], self._l[i], self._l[i + 1]
        T = self.lidar2ego[i]
        return SampleGT(token, None if np.isnan(T).any() else T.copy(), self.agent_keys[a0:a1], self.agent_labels[a0:a1],
                        self.boxes[a0:a1].copy(), self.lane_keys[l0:l1], self.lane_kinds[l0:l1], self.lane_points[l0:l1])

    # ------------------------------------------------------------------ the file's arrays and metadata
    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays this adds to a bank file (`tgt_*`, little-endian numpy)."""
        labels = sorted(set(self.agent_labels))
        kinds = sorted(set(self.lane_kinds))
        out = {}
        for name, values in (("sample", self.samples), ("agent_key", self.agent_keys), ("lane_key", self.lane_keys)):
            out[f"{name}_offsets"], out[f"{name}_bytes"] = encode_strings(values)
        pts = self.lane_points
        point_offsets = np.zeros(len(pts) + 1, dtype=np.int64)
        np.cumsum([len(p) for p in pts], out=point_offsets[1:])
        out.update({
            "lidar2ego": self.lidar2ego.astype(np.float32),  # (S, 4, 4)
            "agent_sample": self.agent_sample, "agent_label": np.array([labels.index(v) for v in self.agent_labels], dtype=np.int64),
            "agent_box": self.boxes.astype(np.float32),  # (A, 7)
            "lane_sample": self.lane_sample, "lane_kind": np.array([kinds.index(v) for v in self.lane_kinds], dtype=np.int64),
            "lane_point_offsets": point_offsets,
            "lane_points": (np.concatenate(pts) if pts else np.zeros((0, 2))).astype(np.float32),  # (P, 2)
        })
        return {PREFIX + k: np.ascontiguousarray(v) for k, v in out.items()}

    def metadata(self) -> dict:
        return {"frame": FRAME, "box": list(BOX_FIELDS), "labels": sorted(set(self.agent_labels)),
                "lane_kinds": sorted(set(self.lane_kinds)), "x_range": list(self.x_range), "y_range": list(self.y_range),
                "samples": len(self.samples), "agents": len(self.agent_keys), "lanes": len(self.lane_keys)}

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict, source) -> "BankTargets":
        """A bank file's `tgt_*` arrays and its `targets` metadata -> BankTargets; every inconsistency is
        a VLPError naming the file."""
        where = f"{source}: bank targets"
        for field in ("frame", "box", "labels", "lane_kinds", "x_range", "y_range"):
            if field not in meta:
                raise VLPError(f"{where}: metadata has no field {field!r}")
        if meta["frame"] != FRAME or list(meta["box"]) != list(BOX_FIELDS):
            raise VLPError(f"{where}: boxes are {meta['box']} in frame {meta['frame']!r}; this version reads "
                           f"{list(BOX_FIELDS)} in frame {FRAME!r}")

        def get(name):
            a = arrays.get(PREFIX + name)
            if a is None:
                raise VLPError(f"{where}: no array {PREFIX + name!r}")
            return a

        names = {n: decode_strings(get(f"{n}_offsets"), get(f"{n}_bytes"), f"{where} {PREFIX}{n}") for n in STRING_LISTS}
        labels, kinds = list(meta["labels"]), list(meta["lane_kinds"])
        agent_label, lane_kind = get("agent_label"), get("lane_kind")
        if (len(agent_label) and (agent_label.min() < 0 or agent_label.max() >= len(labels))) or \
                (len(lane_kind) and (lane_kind.min() < 0 or lane_kind.max() >= len(kinds))):
            raise VLPError(f"{where}: label or lane kind indices outside the metadata's vocabularies")
        offsets, points = get("lane_point_offsets"), get("lane_points")
        if offsets.ndim != 1 or len(offsets) != len(names["lane_key"]) + 1 or offsets[0] != 0 or offsets[-1] != len(points) \
                or (np.diff(offsets) < 0).any() or points.ndim != 2 or points.shape[1] != 2:
            raise VLPError(f"{where}: 'tgt_lane_point_offsets' do not index 'tgt_lane_points' (P, 2) for "
                           f"{len(names['lane_key'])} lanes")
        lidar2ego = get("lidar2ego")
        if lidar2ego.shape != (len(names["sample"]), 4, 4):
            raise VLPError(f"{where}: 'tgt_lidar2ego' is {list(lidar2ego.shape)}, expected [{len(names['sample'])}, 4, 4]")
        box = get("agent_box")
        if box.ndim != 2 or box.shape[1] != len(BOX_FIELDS):
            raise VLPError(f"{where}: 'tgt_agent_box' is {list(box.shape)}, expected (A, {len(BOX_FIELDS)})")
        lanes = [points[a:b] for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist())]
        return cls(names["sample"], lidar2ego, get("agent_sample"), names["agent_key"], [labels[i] for i in agent_label.tolist()],
                   box, get("lane_sample"), names["lane_key"], [kinds[i] for i in lane_kind.tolist()], lanes,
                   meta["x_range"], meta["y_range"], source=source)


__all__ = ["BOX_FIELDS", "FRAME", "BankTargets", "SampleGT", "decode_strings", "encode_strings"]
