"""`VLPHead`: ALP + SLP for a host planner (VAD, UniAD) from one bank file, in three calls.

    head = vlp.VLPHead("bank-train.safetensors", vlp.BEVFormerLayout(PC_RANGE, 200, 200), bev_dim=256)
    t = head.targets(sample_token)                                # per sample, e.g. in the dataset
    losses = head(outs["bev_embed"], outs["ego_feats"], [t, ...])  # {"loss_alp", "loss_slp", stats}

- **The ground truth comes from the bank file** (`cli.py export-bank --targets`,
  `vlp.core.targets`): the ego car, each prompted agent's box and each lane element's polyline of
  the sample, in the ego frame with the sample's lidar2ego, so a host needs no tables and no
  annotation tokens. A host may pass its own boxes instead (`targets(token, boxes=..., keys=...,
  frame=...)`): keys the bank lacks are dropped and counted (`missing="drop"`, the loss dict's
  `vlp_missing`) or refused (`missing="raise"`).
- **Frames are explicit**: `masks(boxes, frame="ego" | "lidar", lidar2ego=T)` moves boxes into
  the layout's grid (a BEVFormer BEV's cells are in the "fl" frame, origin at the lidar); the
  rasterisers refuse footprints in another frame than the grid's.
- **The bank stays out of the state dict**: the embeddings are a plain fp16 attribute (`emb`),
  not a parameter or buffer, so checkpoints, `load_state_dict` and DDP's buffer broadcast never
  see them; `.to()` / `.cuda()` move them with the module (their dtype stays float16). The
  adapters and logit scales (`alp.*`, `slp.*`) are the trainable state.
- **The range is checked**: the tables' range the bank's agents were prompted in against the
  layout's grid (in the ego frame, with the bank's lidar2ego): a mismatch is a VLPError naming
  the `build-tables --x-range/--y-range` that fixes it (`check_range=False` accepts it).

numpy and torch only; usable on torch 1.9+ and Python 3.8+.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from vlp.core.bank import load_bank_file
from vlp.core.bevformer import BEVFormerLayout
from vlp.core.contracts import prompt_key
from vlp.core.errors import VLPError
from vlp.core.grid import BEVGrid
from vlp.core.losses import ALPLoss, SLPLoss
from vlp.core.raster import box_masks, ego_box, polygon_masks, polyline_masks

FRAMES = ("ego", "lidar")  # the frames a host's boxes and points may be given in
MISSING = ("drop", "raise")  # what to do with a key the bank lacks
AREA_KINDS = ("ped_crossing",)  # lane kinds stored as a closed outline: filled, not drawn as a line


@dataclass
class VLPTargets:
    """One sample's ALP / SLP targets in the head's grid (what `VLPHead.forward` takes, one per sample)."""

    sample_token: str
    masks: torch.Tensor  # (N, H, W) bool: the ego car, the agents, the lane elements
    rows: torch.Tensor  # (N,) int64 bank rows of their ALP prompts
    slp_row: int  # the bank row of the sample's SLP prompt (-1: missing, dropped)
    missing: int  # keys of this sample the bank lacks (dropped)


def _lidar_to_ego_2d(T) -> tuple[np.ndarray, float]:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"lidar2ego must be a finite (4, 4) transform (LIDAR_TOP -> ego), got shape {T.shape}")
    return T[:2, 3].copy(), math.atan2(T[1, 0], T[0, 0])


def _as_boxes5(boxes) -> np.ndarray:
    """(N, 5) `x y l w yaw` or (N, 7) `x y z l w h yaw` -> (N, 5)."""
    b = np.asarray(boxes, dtype=np.float64)
    if b.size == 0:
        return np.zeros((0, 5))
    if b.ndim != 2 or b.shape[1] not in (5, 7):
        raise ValueError(f"boxes must be (N, 5) x y l w yaw or (N, 7) x y z l w h yaw, got {b.shape}")
    return b if b.shape[1] == 5 else b[:, [0, 1, 3, 4, 6]]


class VLPHead(nn.Module):
    """ALP + SLP of one bank file for a BEV of `layout` (a `BEVFormerLayout`, or our `BEVGrid`).

    Args:
        bank_path: the bank file (`cli.py export-bank --targets`; without targets, `targets()` needs
            the host's own boxes).
        layout: the host BEV's layout: `BEVFormerLayout(pc_range, bev_h, bev_w)` (VAD, UniAD;
            `forward` takes its `bev_embed`) or a `BEVGrid` in the ego frame (`forward` takes
            `(B, C, H, W)`).
        bev_dim: the BEV channels C; ego_dim: the ego feature's width (default 2 * bev_dim, VAD's
            `ego_feats`).
        missing: "drop" (default) or "raise" for keys the bank lacks.
        lane_width_m: width of the thin masks of dividers and boundaries (>= sqrt(2) x the cell side).
        w_alp, w_slp: the paper's w_enc and w_slp, applied to the returned losses.
        gather: all-gather the pairs over data-parallel ranks (a no-op without torch.distributed).
        bev_layout: "bnc" (VAD's `(B, H*W, C)`) or "nbc" (UniAD's `(H*W, B, C)`).
        check_range: refuse a bank whose tables' range is not the grid's (see the module doc).
    """

    def __init__(self, bank_path, layout, bev_dim: int, ego_dim: int | None = None, missing: str = "drop",
                 lane_width_m: float = 1.0, w_alp: float = 1.0, w_slp: float = 1.0, gather: bool = True,
                 bev_layout: str = "bnc", check_range: bool = True):
        super().__init__()
        if missing not in MISSING:
            raise ValueError(f"missing must be one of {MISSING}, got {missing!r}")
        if not isinstance(layout, (BEVFormerLayout, BEVGrid)):
            raise TypeError(f"layout must be a vlp.BEVFormerLayout or a vlp.BEVGrid, got {type(layout).__name__}")
        self.layout = layout
        self.grid = layout.grid if isinstance(layout, BEVFormerLayout) else layout
        self.bev_layout, self.missing = bev_layout, missing
        self.lane_width_m, self.w_alp, self.w_slp = float(lane_width_m), float(w_alp), float(w_slp)
        self.bank = load_bank_file(bank_path, dtype=torch.float16)
        self.emb = self.bank.emb  # (M, D) float16: a plain attribute, not a parameter or buffer
        self.variant = self.bank.variant
        self._row = dict(zip(self.bank.keys.tolist(), self.bank.key_rows.tolist()))  # key -> row
        self.alp = ALPLoss(text_dim=self.bank.dim, bev_dim=bev_dim, gather=gather)
        self.slp = SLPLoss(text_dim=self.bank.dim, query_dim=2 * bev_dim if ego_dim is None else ego_dim, gather=gather)
        if check_range and self.bank.targets is not None:
            self.check_range()

    # ------------------------------------------------------------------ device moves keep the bank fp16, outside the state
    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        device = fn(torch.zeros(0, dtype=torch.float16)).device  # where .to() / .cuda() / .cpu() sent the parameters
        if self.emb.device != device:
            self.emb = self.emb.to(device)
            self.bank.emb = self.emb
        return out

    # ------------------------------------------------------------------ geometry into the grid
    def _needs(self, lidar2ego, what: str):
        if lidar2ego is None:
            raise ValueError(f"{what} need the sample's lidar2ego (4, 4) transform (LIDAR_TOP -> ego)")
        return lidar2ego

    def grid_boxes(self, boxes, frame: str, lidar2ego=None) -> np.ndarray:
        """Boxes `(N, 5)` x y l w yaw or `(N, 7)` x y z l w h yaw in `frame` ("ego" | "lidar") -> `(N, 5)`
        in the grid's frame. Ego boxes into a BEVFormer grid and lidar boxes into an ego grid need `lidar2ego`."""
        b = _as_boxes5(boxes)
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES} (name the frame your boxes are in), got {frame!r}")
        if self.grid.frame == "fl":
            if frame == "ego":
                return BEVFormerLayout.boxes_from_ego(b, self._needs(lidar2ego, "ego-frame boxes into a BEVFormer grid"))
            return BEVFormerLayout.boxes_from_lidar(b)
        if frame == "ego":
            return b
        _, yaw = _lidar_to_ego_2d(self._needs(lidar2ego, "lidar-frame boxes into an ego grid"))
        return np.c_[self.grid_points(b[:, :2], "lidar", lidar2ego), b[:, 2:4], b[:, 4] + yaw]

    def grid_points(self, xy, frame: str, lidar2ego=None) -> np.ndarray:
        """Points `(K, 2)` in `frame` ("ego" | "lidar") -> `(K, 2)` in the grid's frame."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        if self.grid.frame == "fl":
            if frame == "ego":
                return BEVFormerLayout.points_from_ego(xy, self._needs(lidar2ego, "ego-frame points into a BEVFormer grid"))
            return BEVFormerLayout.points_from_lidar(xy)
        if frame == "ego":
            return xy
        t, yaw = _lidar_to_ego_2d(self._needs(lidar2ego, "lidar-frame points into an ego grid"))
        c, s = math.cos(yaw), math.sin(yaw)
        return np.stack([c * xy[:, 0] - s * xy[:, 1] + t[0], s * xy[:, 0] + c * xy[:, 1] + t[1]], 1)

    def masks(self, boxes, frame: str, lidar2ego=None) -> np.ndarray:
        """Boxes in `frame` -> `(N, H, W)` bool masks in the head's grid."""
        return box_masks(self.grid_boxes(boxes, frame, lidar2ego), self.grid, frame=self.grid.frame)

    def lane_masks(self, lanes, kinds, frame: str, lidar2ego=None) -> np.ndarray:
        """Polylines `(K, 2)` in `frame` with their kinds -> `(L, H, W)` bool: a ped crossing filled, the others thin."""
        H, W = self.grid.bev_h, self.grid.bev_w
        pts = [self.grid_points(p, frame, lidar2ego) for p in lanes]
        area = np.array([k in AREA_KINDS for k in kinds], dtype=bool)
        out = np.zeros((len(pts), H, W), dtype=bool)
        if area.any():
            out[area] = polygon_masks([p for p, a in zip(pts, area) if a], self.grid, frame=self.grid.frame)
        if (~area).any():
            out[~area] = polyline_masks([p for p, a in zip(pts, area) if not a], self.grid, self.lane_width_m,
                                        frame=self.grid.frame)
        return out

    # ------------------------------------------------------------------ per sample
    def _rows(self, keys: list, token: str) -> tuple[np.ndarray, np.ndarray]:
        """keys -> (rows (n,), found (n,) bool); with missing="raise" an unknown key is a VLPError."""
        rows = np.array([self._row.get(k, -1) for k in keys], dtype=np.int64)
        found = rows >= 0
        if self.missing == "raise" and not found.all():
            lost = [k for k, f in zip(keys, found) if not f]
            raise VLPError(f"{self.bank.source}: {len(lost)} of {len(keys)} prompt keys of sample {token!r} are not in the "
                           f"bank file (e.g. {lost[:3]}); pass missing='drop' to leave them out (counted as vlp_missing), "
                           f"or export the bank of the split and variant you train on")
        return rows, found

    def targets(self, sample_token: str, boxes=None, keys=None, frame: str | None = None, lidar2ego=None) -> VLPTargets:
        """One sample's targets in the head's grid: the ego car, its agents, its lane elements.

        Without `boxes`, the agents and their keys are the bank file's (`export-bank --targets`), in the
        ego frame with the bank's lidar2ego of the sample (`lidar2ego` overrides it). With `boxes`
        (the host's own GT, `(N, 5)` or `(N, 7)`), `keys` are their annotation tokens and `frame`
        ("ego" | "lidar") is required; the lane elements still come from the bank when it has them.
        """
        gt = None
        tgts = self.bank.targets
        if tgts is not None and sample_token in tgts:
            gt = tgts.sample(sample_token)
        elif boxes is None:
            if tgts is None:
                raise VLPError(f"{self.bank.source}: the bank file holds no targets; re-export it with: python cli.py "
                               f"export-bank --work WORK --lm {self.bank.lm} --split SPLIT --targets --out {self.bank.source}"
                               f" (or pass the host's own boxes, keys and frame)")
            if self.missing == "raise":
                tgts.sample(sample_token)  # raises, naming the token and the file
            H, W = self.grid.bev_h, self.grid.bev_w  # dropped whole: one missing sample
            return VLPTargets(sample_token, torch.zeros((0, H, W), dtype=torch.bool), torch.zeros(0, dtype=torch.long), -1, 1)
        T = lidar2ego if lidar2ego is not None else (None if gt is None else gt.lidar2ego)
        if boxes is not None:
            if frame is None or keys is None:
                raise ValueError("the host's own boxes need their keys (annotation tokens) and frame ('ego' | 'lidar')")
            if len(keys) != len(_as_boxes5(boxes)):
                raise ValueError(f"{len(keys)} keys for {len(_as_boxes5(boxes))} boxes")
            agent_keys = [prompt_key("alp", "fg", self.variant, str(k)) for k in keys]
            agent_masks = self.masks(boxes, frame, T)
        else:
            agent_keys, agent_masks = list(gt.agent_keys), self.masks(gt.boxes, "ego", T)
        lane_keys, lane_masks = [], np.zeros((0, self.grid.bev_h, self.grid.bev_w), dtype=bool)
        if gt is not None and gt.lane_keys:
            lane_keys, lane_masks = list(gt.lane_keys), self.lane_masks(gt.lanes, gt.lane_kinds, "ego", T)
        ego_masks = self.masks(ego_box(), "ego", T)  # (1, H, W)
        keys_all = [prompt_key("alp", "ego", self.variant, sample_token)] + agent_keys + lane_keys
        masks = np.concatenate([ego_masks, agent_masks, lane_masks])  # (N, H, W), in the order of keys_all
        rows, found = self._rows(keys_all + [prompt_key("slp", "ego", self.variant, sample_token)], sample_token)
        slp_row = int(rows[-1])
        rows, found = rows[:-1], found[:-1]
        n_missing = int((~found).sum()) + int(slp_row < 0)
        return VLPTargets(sample_token, torch.from_numpy(masks[found]), torch.from_numpy(rows[found]), slp_row, n_missing)

    # ------------------------------------------------------------------ the range the bank's agents were prompted in
    def grid_ego_range(self, lidar2ego=None) -> tuple[tuple[float, float], tuple[float, float]]:
        """The grid's cells as an ego-frame `(x_range, y_range)` (a BEVFormer grid via `lidar2ego`)."""
        g = self.grid
        if g.frame == "ego":
            return tuple(g.x_range), tuple(g.y_range)
        t, yaw = _lidar_to_ego_2d(lidar2ego)
        f = np.array([g.x_range[0], g.x_range[1], g.x_range[1], g.x_range[0]])
        left = np.array([g.y_range[0], g.y_range[0], g.y_range[1], g.y_range[1]])
        lidar = np.stack([-left, f], 1)  # FL (forward, left) -> lidar (x right, y forward)
        c, s = math.cos(yaw), math.sin(yaw)
        ego = np.stack([c * lidar[:, 0] - s * lidar[:, 1] + t[0], s * lidar[:, 0] + c * lidar[:, 1] + t[1]], 1)
        return (float(ego[:, 0].min()), float(ego[:, 0].max())), (float(ego[:, 1].min()), float(ego[:, 1].max()))

    def check_range(self, tolerance_m: float | None = None) -> None:
        """Refuse a bank whose tables' range (where agents got prompts) differs from the grid's by more
        than `tolerance_m` (default: one cell) for any calibration of its samples: agents the grid does
        not see would get empty masks, agents it sees no prompt. The message names the fix."""
        tg = self.bank.targets
        tol = max(self.grid.dx, self.grid.dy) if tolerance_m is None else float(tolerance_m)
        if self.grid.frame == "ego":
            calibrations = [None]
        else:
            T = tg.lidar2ego[~np.isnan(tg.lidar2ego).any(axis=(1, 2))]
            if not len(T):
                return  # no calibration to place the grid with: targets() will ask for lidar2ego
            calibrations = np.unique(np.round(T, 4), axis=0)
        ranges = [self.grid_ego_range(T) for T in calibrations]
        bank = (tg.x_range, tg.y_range)
        worst = max(max(abs(r[a][i] - bank[a][i]) for a in (0, 1) for i in (0, 1)) for r in ranges)
        if worst <= tol:
            return
        x = (max(r[0][0] for r in ranges), min(r[0][1] for r in ranges))  # inside every sample's grid
        y = (max(r[1][0] for r in ranges), min(r[1][1] for r in ranges))
        raise VLPError(
            f"{self.bank.source}: the bank's agents were prompted in the tables' range ego x {list(tg.x_range)}, "
            f"y {list(tg.y_range)}, but the grid covers ego x [{x[0]:.2f}, {x[1]:.2f}], y [{y[0]:.2f}, {y[1]:.2f}] "
            f"(off by up to {worst:.2f} m, more than {tol:.2f} m): agents near the edges would get empty masks or "
            f"no prompt. Build the tables and prompts in the grid's range: python cli.py build-prompts --dataroot DATAROOT "
            f"--work WORK --x-range={x[0]:.2f},{x[1]:.2f} --y-range={y[0]:.2f},{y[1]:.2f}, then embed and "
            f"export-bank --targets again (or pass check_range=False to accept it)")

    # ------------------------------------------------------------------ the losses
    def forward(self, bev, ego_feats, targets) -> dict:
        """bev: the host's `bev_embed` (a BEVFormerLayout's "bnc" / "nbc") or `(B, C, H, W)`; ego_feats
        `(B, C')` or `(B, 1, C')`; targets: one `VLPTargets` per sample, in the batch's order -> the
        weighted `loss_alp`, `loss_slp` and detached stats (`alp_*`, `slp_*`, `vlp_missing`)."""
        if bev.dim() == 3:
            if not isinstance(self.layout, BEVFormerLayout):
                raise ValueError(f"a 3-d bev {tuple(bev.shape)} needs a BEVFormerLayout; this head's layout is a BEVGrid")
            bev = self.layout.to_bchw(bev, self.bev_layout)  # (B, C, H, W)
        if len(targets) != bev.shape[0]:
            raise ValueError(f"{len(targets)} targets for a batch of {bev.shape[0]}")
        device = bev.device
        masks = torch.cat([t.masks for t in targets]).to(device)  # (N, H, W)
        rows = torch.cat([t.rows for t in targets]).to(device)  # (N,)
        bidx = torch.cat([torch.full((len(t.rows),), b, dtype=torch.long) for b, t in enumerate(targets)]).to(device)  # (N,)
        emb = self.emb if self.emb.device == device else self.emb.to(device)  # (M, D) float16
        la = self.alp(bev, masks, bidx, emb[rows].float(), rows)  # rows double as text ids: equal row = same text
        keep = torch.tensor([t.slp_row >= 0 for t in targets], dtype=torch.bool, device=ego_feats.device)  # (B,)
        s_rows = torch.tensor([t.slp_row for t in targets if t.slp_row >= 0], dtype=torch.long, device=device)  # (B',)
        ego = ego_feats[:, 0] if ego_feats.dim() == 3 else ego_feats  # (B, C')
        ls = self.slp(ego[keep], emb[s_rows].float(), s_rows)
        out = {"loss_alp": self.w_alp * la["loss_alp"], "loss_slp": self.w_slp * ls["loss_slp"]}
        out.update({k: v.detach().float() for k, v in {**la, **ls}.items() if not k.startswith("loss")})
        out["vlp_missing"] = torch.tensor(float(sum(t.missing for t in targets)), device=device)
        return out


__all__ = ["AREA_KINDS", "FRAMES", "MISSING", "VLPHead", "VLPTargets"]
