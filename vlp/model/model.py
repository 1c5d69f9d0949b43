"""The camera-to-BEV driving model: image CNN -> Lift-Splat -> BEV encoder -> occupancy + planner.

`DrivingModel(cfg.model).forward(batch)` takes
  images     (B, N, 3, H, W) uint8 (resized camera images, N = 6 cameras)
  intrinsics (B, N, 3, 3) float (already scaled to the resized image)
  cam2ego    (B, N, 4, 4) float (camera frame: x right, y down, z forward -> current ego frame)
  command    (B,) long (0 right, 1 left, 2 straight)
  ego_status (B, 6) float (only read when `use_ego_status`)
  can_bus    (B, 9) float (only read when `use_can_bus`; added to every BEV cell, as VAD/UniAD)
  ego_hist   (B, 4, 2) + ego_hist_mask (B, 4) (only read when `use_ego_hist`)
  hist_images (B, K, N, 3, H, W), hist_intrinsics, hist_cam2ego (each in its own ego frame), hist_T
             (B, K, 4, 4: history ego frame -> current), hist_can_bus (only when `history` = K > 0);
  front_band (B, 3, h, w) uint8 (only with `front_band`: CAM_FRONT's horizon band, vlp/model/band.py)
  optional: hist_feats or hist_bev, the history frames' parts computed before (`forward`'s doc)
and returns `{"bev": (B, C, H, W), "ego_feat": (B, C), "traj": (B, 3, 6, 2), "occ_logits": (B, K, H, W),
"depth_logits": (B, N, D, fH, fW) or None with `blind`}`, plus "band_feat" (B, front_band_dim) with
`front_band`. In the camera-only regime (`vlp.model.config.regime_of`) the model reads
nothing derived from the ego poses: no status, no CAN bus, and history frames in their own frames.
The BEV map follows `vlp/core/grid.py` (rows along x forward from x_min, columns along y left from y_min).
With `planner_base = "ego-mlp"` the waypoints are `EgoBase` (the `ego-mlp-full` reference MLP on the
ego inputs, fitted first by `fit_ego_base` and kept fixed) plus the ego query's head as a residual
whose last layer starts at zero, so the planner starts at its blind reference and learns only what the
BEV adds. With `blind` the camera branch is removed (the lifted BEV is zeros): the blind twin.
The model holds no VLP parts: the adapters and logit scales live in the losses, so the
inference model is the baseline's, parameter for parameter.

Pixel convention: the intrinsics map camera rays to continuous pixel coordinates where the
image spans [0, W] x [0, H]; scaling an image by (sx, sy) scales row 0 of K by sx and row 1
by sy. A feature cell (i, j) of a stride-(s_h, s_w) feature map sits at pixel
((j + 0.5) * s_w, (i + 0.5) * s_h).
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from vlp.model.config import ModelConfig
from vlp.core.grid import BEVGrid

CAN_BUS_DIM = 9  # samples.can_bus (data/tables/samples.py)
HIST_STEPS = 4  # samples.ego_hist_traj: the previous 4 keyframes (2 s)
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


def _autocast_dtype(device: torch.device):
    """The autocast dtype active for `device`, or None outside autocast."""
    if not torch.is_autocast_enabled(device.type):
        return None
    return torch.get_autocast_dtype(device.type)


def grid_of(cfg: ModelConfig) -> BEVGrid:
    return BEVGrid(x_range=tuple(cfg.x_range), y_range=tuple(cfg.y_range), bev_h=cfg.bev_h, bev_w=cfg.bev_w)


class ConvBNReLU(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1):
        super().__init__(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ResBlock(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(ConvBNReLU(c, c), nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x):
        return F.relu(x + self.body(x))


class ImageBackbone(nn.Module):
    """Small CNN (random init): a strided stem, then one strided stage per extra channel entry."""

    def __init__(self, channels: tuple, blocks: int):
        super().__init__()
        layers: list[nn.Module] = [ConvBNReLU(3, channels[0], stride=2)]
        for cin, cout in zip(channels[:-1], channels[1:]):
            layers.append(ConvBNReLU(cin, cout, stride=2))
            layers.extend(ResBlock(cout) for _ in range(blocks))
        self.layers = nn.Sequential(*layers)
        self.stride = 2 ** len(channels)
        self.out_channels = channels[-1]

    def forward(self, x):
        return self.layers(x)  # (B*N, C_b, H/stride, W/stride)


class LiftSplat(nn.Module):
    """Per-pixel depth distribution x image features, splatted into the BEV grid (sum pooling)."""

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__()
        self.D, self.C = cfg.depth_bins, cfg.image_channels
        self.grid = grid_of(cfg)
        self.z_range = tuple(cfg.z_range)
        self.depth_net = nn.Conv2d(in_channels, self.D + self.C, 1)
        self.method = cfg.splat
        self.register_buffer("depths", torch.linspace(cfg.depth_min, cfg.depth_max, self.D), persistent=False)

    def geometry(self, intrinsics, cam2ego, feat_hw: tuple, image_hw: tuple):
        """Ego-frame points of every (depth bin, feature cell): (B, N, D, fH, fW, 3)."""
        fH, fW = feat_hw
        H, W = image_hw
        dev, dt = intrinsics.device, intrinsics.dtype
        v = (torch.arange(fH, device=dev, dtype=dt) + 0.5) * (H / fH)  # (fH,) pixel rows
        u = (torch.arange(fW, device=dev, dtype=dt) + 0.5) * (W / fW)  # (fW,) pixel cols
        d = self.depths.to(dt)  # (D,)
        uu = u.view(1, 1, fW).expand(self.D, fH, fW)
        vv = v.view(1, fH, 1).expand(self.D, fH, fW)
        dd = d.view(self.D, 1, 1).expand(self.D, fH, fW)
        frustum = torch.stack([uu * dd, vv * dd, dd], -1)  # (D, fH, fW, 3) homogeneous pixel x depth
        rot = cam2ego[..., :3, :3] @ torch.linalg.inv(intrinsics)  # (B, N, 3, 3)
        pts = torch.einsum("bnij,dhwj->bndhwi", rot, frustum)  # (B, N, D, fH, fW, 3)
        return pts + cam2ego[..., :3, 3][:, :, None, None, None, :]

    def cell_index(self, pts):
        """Flat BEV cell index (row * W + col) of each point and whether it lies in the grid: (...,), (...,)."""
        g = self.grid
        pts = pts.double()  # float64 like BEVGrid.to_cell: a point on a cell edge gets the same cell everywhere
        row = torch.floor((pts[..., 0] - g.x_range[0]) / g.dx).long()
        col = torch.floor((pts[..., 1] - g.y_range[0]) / g.dy).long()
        z = pts[..., 2]
        valid = (row >= 0) & (row < g.bev_h) & (col >= 0) & (col < g.bev_w) & (z >= self.z_range[0]) & (z < self.z_range[1])
        return row * g.bev_w + col, valid

    def splat(self, depth_prob, feats, pts):
        """depth_prob (B, N, D, fH, fW), feats (B, N, C, fH, fW), pts (B, N, D, fH, fW, 3) -> (B, C, H, W)."""
        if self.method == "index_add":
            return self.splat_index_add(depth_prob, feats, pts)
        return self.splat_matmul(depth_prob, feats, pts)

    def splat_index_add(self, depth_prob, feats, pts):
        """The reference: the (B, N, D, fH, fW, C) outer product, summed into its cells with index_add."""
        B = depth_prob.shape[0]
        g = self.grid
        C = feats.shape[2]
        x = depth_prob.unsqueeze(-1) * feats.permute(0, 1, 3, 4, 2).unsqueeze(2)  # (B, N, D, fH, fW, C)
        idx, valid = self.cell_index(pts)  # (B, N, D, fH, fW)
        idx = idx + torch.arange(B, device=idx.device).view(B, 1, 1, 1, 1) * (g.bev_h * g.bev_w)
        flat_valid = valid.reshape(-1)
        out = x.new_zeros(B * g.bev_h * g.bev_w, C)
        out.index_add_(0, idx.reshape(-1)[flat_valid], x.reshape(-1, C)[flat_valid])  # (B*H*W, C)
        return out.view(B, g.bev_h, g.bev_w, C).permute(0, 3, 1, 2).contiguous()  # (B, C, H, W)

    def splat_matmul(self, depth_prob, feats, pts):
        """The same sum as one batched matmul: BEV (G, C) = S (G, P) @ features (P, C) per sample, where
        S[cell, pixel] = the pixel's depth probabilities summed over the bins that land in the cell
        (G = bev_h * bev_w cells, P = N * fH * fW feature pixels). S is built with one scatter_add of
        B*N*D*fH*fW weights, in the matmul's dtype (float32, or bf16 under autocast: the matmul
        would round S to it anyway); the matmul runs on the matrix units.
        Never materialises the (B, N, D, fH, fW, C) outer product, forward or backward."""
        B, N, D, fH, fW = depth_prob.shape
        g = self.grid
        G, P, C = g.bev_h * g.bev_w, N * fH * fW, feats.shape[2]
        idx, valid = self.cell_index(pts)  # (B, N, D, fH, fW)
        dt = _autocast_dtype(depth_prob.device) or torch.float32  # S is built in the dtype the matmul runs in
        w = (depth_prob.float() * valid).permute(0, 2, 1, 3, 4).reshape(B, D * P).to(dt)  # (B, D*P) weights, pixel-major per bin
        cell = torch.where(valid, idx, 0).permute(0, 2, 1, 3, 4).reshape(B, D, P)  # (B, D, P)
        flat = (cell * P + torch.arange(P, device=cell.device)).reshape(B, D * P)  # (B, D*P) index into (G, P)
        S = w.new_zeros(B, G * P).scatter_add_(1, flat, w).view(B, G, P)  # (B, G, P)
        f = feats.permute(0, 1, 3, 4, 2).reshape(B, P, C)  # (B, P, C)
        out = torch.bmm(S, f)  # (B, G, C)
        return out.view(B, g.bev_h, g.bev_w, C).permute(0, 3, 1, 2)  # (B, C, H, W), channels-last memory

    def forward(self, out, intrinsics, cam2ego, image_hw):
        """The depth net's output `out` (B*N, D + C_img, fH, fW) (`DrivingModel.image_features`) -> BEV
        (B, C_img, H, W) and the depth logits (B, N, D, fH, fW) (for a depth loss)."""
        B, N = intrinsics.shape[:2]
        fH, fW = out.shape[-2:]
        out = out.view(B, N, self.D + self.C, fH, fW)
        depth_logits = out[:, :, : self.D]  # (B, N, D, fH, fW)
        depth_prob = depth_logits.float().softmax(2)  # (B, N, D, fH, fW)
        feats = out[:, :, self.D :]  # (B, N, C_img, fH, fW)
        pts = self.geometry(intrinsics.float(), cam2ego.float(), (fH, fW), image_hw)
        return self.splat(depth_prob, feats, pts), depth_logits  # (B, C_img, H, W), (B, N, D, fH, fW)


def sine_pos_embed(grid: BEVGrid, dim: int) -> torch.Tensor:
    """Fixed 2D sine positional encoding of the BEV cell centres (metres): (H*W, dim)."""
    xs = torch.tensor(grid.cell_centres()[0], dtype=torch.float32)
    ys = torch.tensor(grid.cell_centres()[1], dtype=torch.float32)
    half = dim // 2
    freqs = torch.exp(torch.arange(0, half, 2, dtype=torch.float32) * (-math.log(1000.0) / half))  # (half/2,)

    def enc(v, span):
        a = (v / span)[:, None] * freqs[None] * 2 * math.pi * 8  # (L, half/2)
        return torch.cat([a.sin(), a.cos()], -1)  # (L, half)

    ex = enc(xs, grid.x_range[1] - grid.x_range[0])  # (H, half)
    ey = enc(ys, grid.y_range[1] - grid.y_range[0])  # (W, half)
    pe = torch.cat([ex[:, None].expand(-1, len(ys), -1), ey[None].expand(len(xs), -1, -1)], -1)  # (H, W, 2*half)
    pe = pe.reshape(-1, pe.shape[-1])
    if pe.shape[1] < dim:
        pe = F.pad(pe, (0, dim - pe.shape[1]))
    return pe  # (H*W, dim)


class DecoderLayer(nn.Module):
    """Pre-norm cross-attention of the ego query over BEV tokens, then an FFN."""

    def __init__(self, c: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(c)
        self.attn = nn.MultiheadAttention(c, heads, dropout=dropout, batch_first=True)
        self.norm_f = nn.LayerNorm(c)
        self.ffn = nn.Sequential(nn.Linear(c, ffn), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn, c))
        self.drop = nn.Dropout(dropout)

    def forward(self, q, keys, values):
        a, _ = self.attn(self.norm_q(q), keys, values, need_weights=False)  # (B, 1, C)
        q = q + self.drop(a)
        return q + self.drop(self.ffn(self.norm_f(q)))  # (B, 1, C)


EGO_FEATURES = 6 + 3 + CAN_BUS_DIM + HIST_STEPS * 3  # status, command one-hot, CAN bus, past positions + mask
EGO_MLP_HIDDEN, EGO_MLP_LAYERS = 128, 2  # vlp.baselines.EgoMLPConfig's defaults


def ego_features(command, ego_status, can_bus, ego_hist, ego_hist_mask) -> torch.Tensor:
    """The ego inputs of camera+ego as one vector (B, 30): ego status (6), the command one-hot (3), the
    CAN bus (9), the previous 4 keyframes' positions (8, 0 where masked) and their mask (4)."""
    m = ego_hist_mask.float()[..., None]  # (B, 4, 1)
    hist = torch.nan_to_num(ego_hist.float()) * m  # (B, 4, 2)
    cmd = F.one_hot(command.long(), 3).float()  # (B, 3)
    parts = [torch.nan_to_num(ego_status.float()), cmd, torch.nan_to_num(can_bus.float()), hist.flatten(1), m.flatten(1)]
    return torch.cat(parts, 1)  # (B, 30)


class EgoBase(nn.Module):
    """The blind reference planner inside the model: AD-MLP on `ego_features` (normalised by the train
    split's mean / std, buffers saved with the weights) -> (B, fut_steps, 2) positions, the same
    network and recipe as `vlp.baselines.train_ego_mlp` (2 hidden layers of 128, ReLU)."""

    def __init__(self, fut_steps: int):
        super().__init__()
        layers, d = [], EGO_FEATURES
        for _ in range(EGO_MLP_LAYERS):
            layers += [nn.Linear(d, EGO_MLP_HIDDEN), nn.ReLU()]
            d = EGO_MLP_HIDDEN
        layers.append(nn.Linear(d, fut_steps * 2))
        self.net = nn.Sequential(*layers)
        self.fut_steps = fut_steps
        self.register_buffer("mean", torch.zeros(EGO_FEATURES))
        self.register_buffer("std", torch.ones(EGO_FEATURES))

    def standardise(self, feats):
        """`ego_features` (B, 30) as the MLP reads them: (feats - train mean) / train std, float32."""
        return (feats.float() - self.mean) / self.std

    def forward(self, feats):
        with torch.autocast(feats.device.type, enabled=False):
            return self.net(self.standardise(feats)).view(-1, self.fut_steps, 2)  # (B, T, 2)


def fit_l1(net: nn.Module, opt, sched, x: torch.Tensor, y: torch.Tensor, m: torch.Tensor, batch_size: int,
           gen: torch.Generator, total: int, on_step=None) -> float:
    """The ego MLPs' training loop: `total` steps over shuffled epochs of masked mean L1 between
    `net(x)` (reshaped to `y`'s (B, T, 2)) and `y`, weighted by `m` (N, T, 1); `on_step()` after each
    step (a progress bar). Shared by the in-model base (`fit_ego_base`) and `vlp.eval.baselines`, so
    both fit with one recipe. Returns the last batch's loss."""
    loss_val, step = float("nan"), 0
    while step < total:
        perm = torch.randperm(len(x), generator=gen)
        for i in range(0, len(x), batch_size):
            if step >= total:
                break
            step += 1
            b = perm[i : i + batch_size]
            pred = net(x[b]).reshape(y[b].shape)  # (b, T, 2)
            loss = ((pred - y[b]).abs() * m[b]).sum() / (m[b].sum() * 2).clamp(min=1)  # mean L1 over valid coords
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            loss_val = float(loss.detach())
            if on_step is not None:
                on_step()
    return loss_val


def fit_ego_base(base: EgoBase, feats: torch.Tensor, traj: torch.Tensor, mask: torch.Tensor, seed: int,
                 lr: float = 1e-3, batch_size: int = 256, epochs: int = 150, max_steps: int = 2000) -> dict:
    """Fit `base` in place on `feats (N, 30)`, GT `traj (N, T, 2)`, `mask (N, T)` with
    `vlp.baselines.train_ego_mlp`'s recipe: inputs standardised, Adam, cosine to 1 %, L1 on the valid
    steps, seeded init and shuffling (the CPU, one thread). Returns {"steps", "final_loss_l1"}."""
    feats = feats.float().cpu()
    mask = mask.bool().cpu()
    traj = torch.where(mask[..., None], torch.nan_to_num(traj.float().cpu()), torch.zeros(()))
    std = feats.std(0, unbiased=False)
    base.mean.copy_(feats.mean(0))
    base.std.copy_(torch.where(std > 1e-6, std, torch.ones(())))
    torch.manual_seed(seed)
    for mod in base.net:
        if isinstance(mod, nn.Linear):
            mod.reset_parameters()
    params = list(base.net.parameters())
    frozen = [not p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=lr)
    spe = (len(feats) + batch_size - 1) // batch_size
    total = max(1, min(epochs * spe, max_steps))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    gen = torch.Generator().manual_seed(seed)
    m = mask.float()[..., None]  # (N, T, 1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    was = base.training
    base.train()
    try:
        with torch.enable_grad():
            loss_val = fit_l1(base, opt, sched, feats, traj, m, batch_size, gen, total)
    finally:
        torch.set_num_threads(threads)
        base.train(was)
        for p, f in zip(params, frozen):
            p.requires_grad_(not f)
    return {"steps": total, "final_loss_l1": loss_val}


BAND_SHIFT_PX = 24  # front band, training only: a horizontal shift of up to this many pixels (where a lamp
BAND_GAIN = (0.8, 1.2)  # sits across the road varies; its colour and height do not) and a brightness gain


class FrontBand(nn.Module):
    """CAM_FRONT's horizon band (B, 3, h, w) uint8 -> (B, dim) features: four stride-2 convolutions, a max
    over the band (a lamp is a few pixels anywhere in it), a linear bottleneck (bench/bench_frontcrop.py's
    probe, whose told band reached 0.79 - 0.84x `ego-mlp-full` at 160 train scenes). `zero_input`: the
    blind twin's band (`images=false`), the same compute on a blank band."""

    def __init__(self, dim: int, zero_input: bool = False):
        super().__init__()
        self.zero_input = zero_input
        self.cnn = nn.Sequential(
            nn.Conv2d(3, 16, 5, 2, 2), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, 2, 1), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU())
        self.neck = nn.Linear(64, dim)

    @torch.compiler.disable
    def augment(self, x: torch.Tensor) -> torch.Tensor:
        """Training only: one horizontal shift for the batch, a brightness gain per sample (float in, 0-255)."""
        k = int(torch.randint(-BAND_SHIFT_PX, BAND_SHIFT_PX + 1, (1,)))
        gain = BAND_GAIN[0] + (BAND_GAIN[1] - BAND_GAIN[0]) * torch.rand(len(x), 1, 1, 1, device=x.device)
        return (torch.roll(x, k, dims=3) * gain).clamp(0, 255)

    def forward(self, band: torch.Tensor) -> torch.Tensor:
        x = band.float()
        if self.training:
            x = self.augment(x)
        x = x / 255.0 - 0.5
        if self.zero_input:
            x = torch.zeros_like(x)
        return self.neck(self.cnn(x).amax(dim=(2, 3)))  # (B, dim)


class Planner(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.bev_channels
        self.cfg = cfg
        self.ego_query = nn.Parameter(torch.randn(1, 1, c) * 0.02)
        self.cmd_embed = nn.Embedding(cfg.num_commands, c)
        self.status_mlp = nn.Sequential(nn.Linear(6, c), nn.ReLU(), nn.Linear(c, c)) if cfg.use_ego_status else None
        self.hist_mlp = nn.Sequential(nn.Linear(HIST_STEPS * 3, c), nn.ReLU(), nn.Linear(c, c)) if cfg.use_ego_hist else None
        self.register_buffer("pos", sine_pos_embed(grid_of(cfg), c), persistent=False)  # (H*W, C)
        self.pos_proj = nn.Linear(c, c)
        self.layers = nn.ModuleList(DecoderLayer(c, cfg.planner_heads, cfg.planner_ffn, cfg.dropout) for _ in range(cfg.planner_layers))
        self.norm = nn.LayerNorm(c)
        head_in = c + (EGO_FEATURES if cfg.residual_ego else 0)  # residual_ego: + the base's standardised inputs
        head_in += cfg.front_band_dim if cfg.front_band else 0  # front_band: + the band's features
        self.band_drop = nn.Dropout(0.2) if cfg.front_band else None
        w = cfg.head_width or c
        hidden = [nn.Linear(head_in, w), nn.ReLU()]
        for _ in range(cfg.head_layers - 1):
            hidden += [nn.Linear(w, w), nn.ReLU()]
        self.head = nn.Sequential(*hidden, nn.Linear(w, cfg.num_commands * cfg.fut_steps * 2))
        self.base = EgoBase(cfg.fut_steps) if cfg.planner_base == "ego-mlp" else None
        if self.base is not None:  # the residual starts at 0: the planner starts at the base's trajectory
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)
            if cfg.planner_base_frozen:
                self.base.requires_grad_(False)

    def forward(self, bev, command, ego_status=None, ego_hist=None, ego_hist_mask=None, can_bus=None, band_feat=None):
        B, C = bev.shape[:2]
        tokens = bev.flatten(2).transpose(1, 2)  # (B, H*W, C)
        keys = tokens + self.pos_proj(self.pos)[None]  # (B, H*W, C)
        q = self.ego_query.expand(B, -1, -1) + self.cmd_embed(command)[:, None]  # (B, 1, C)
        if self.status_mlp is not None:
            q = q + self.status_mlp(ego_status.float())[:, None]
        if self.hist_mlp is not None:
            m = ego_hist_mask.float()[..., None]  # (B, 4, 1)
            h = torch.cat([ego_hist.float() * m, m], -1).flatten(1)  # (B, 12): masked positions + the mask
            q = q + self.hist_mlp(h)[:, None]
        for layer in self.layers:
            q = layer(q, keys, tokens)  # (B, 1, C)
        ego_feat = self.norm(q[:, 0])  # (B, C)
        return ego_feat, self.decode(ego_feat, command, ego_status, ego_hist, ego_hist_mask, can_bus, band_feat)

    def decode(self, ego_feat, command, ego_status=None, ego_hist=None, ego_hist_mask=None, can_bus=None, band_feat=None):
        """The waypoints (B, 3, T, 2) from the ego query's feature (B, C): the head (+ the frozen base). Apart
        from `forward` so that `train.head_epochs` can train the head on the frozen model's ego features."""
        B = ego_feat.shape[0]
        feats = None if self.base is None else ego_features(command, ego_status, can_bus, ego_hist, ego_hist_mask)
        with torch.autocast(ego_feat.device.type, enabled=False):  # waypoints in float32: bf16 would round 15 m to 6 cm steps
            head_in = ego_feat.float() if self.cfg.head_query else torch.zeros_like(ego_feat, dtype=torch.float32)
            if self.cfg.residual_ego:  # (B, C + 30): the ego inputs as the base reads them
                head_in = torch.cat([head_in, self.base.standardise(feats)], 1)
            if self.band_drop is not None:  # (B, ... + front_band_dim): what the front band saw
                head_in = torch.cat([head_in, self.band_drop(band_feat.float())], 1)
            deltas = self.head(head_in).view(B, self.cfg.num_commands, self.cfg.fut_steps, 2)  # (B, 3, 6, 2)
        traj = deltas.cumsum(2)  # positions = cumulative per-step displacements
        if self.base is not None:  # the ego MLP's trajectory for the given command, plus the BEV residual
            if self.cfg.planner_base_frozen:
                self.base.eval()
            base = self.base(feats)  # (B, T, 2)
            traj = traj + base[:, None]
        return traj


class DrivingModel(nn.Module):
    """Cameras (+ history frames, + ego status in camera+ego) -> BEV -> occupancy + planner (see the module doc)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = grid_of(cfg)
        self.backbone = ImageBackbone(tuple(cfg.backbone_channels), cfg.backbone_blocks)
        self.lift = LiftSplat(cfg, self.backbone.out_channels)
        c, ci = cfg.bev_channels, cfg.image_channels
        if cfg.bev_pos:
            self.register_buffer("bev_sine", sine_pos_embed(self.grid, ci), persistent=False)  # (H*W, C_img)
            self.bev_pos = nn.Linear(ci, ci)
        # VAD's can_bus_mlp (Linear, ReLU, Linear, ReLU, LayerNorm: can_bus_norm=True): raw metres, m/s and rad in
        self.can_mlp = nn.Sequential(nn.Linear(CAN_BUS_DIM, ci), nn.ReLU(), nn.Linear(ci, ci), nn.ReLU(),
                                     nn.LayerNorm(ci)) if cfg.use_can_bus else None
        self.bev_encoder = nn.Sequential(ConvBNReLU(ci, c), *[ResBlock(c) for _ in range(cfg.bev_blocks)])
        # temporal fusion: the current BEV plus a 1x1 mix of [current, history_1..K] (residual)
        self.temporal = ConvBNReLU(c * (cfg.history + 1), c, k=1) if cfg.history > 0 else None
        self.occ_head = nn.Sequential(ConvBNReLU(c, c), nn.Conv2d(c, cfg.num_classes, 1))
        self.planner = Planner(cfg)
        # the front band (issue 19); the blind twins: zeroed with the images (images=false) or removed (blind)
        self.front_band = FrontBand(cfg.front_band_dim, zero_input=not cfg.images) if cfg.front_band and not cfg.blind else None
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1) * 255, persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD).view(1, 3, 1, 1) * 255, persistent=False)
        self.memory_format = torch.contiguous_format  # channels_last(): NHWC activations for the convolutions

    def channels_last(self) -> "DrivingModel":
        """Convert the convolution weights and the activations to NHWC (oneDNN / cuDNN's fast layout)."""
        self.memory_format = torch.channels_last
        return self.to(memory_format=torch.channels_last)

    def image_features(self, images):
        """The cameras' part of a keyframe that depends on its pixels alone (no calibration, no pose): the
        backbone and the depth net, (B, N, 3, H, W) uint8 -> (B*N, D + C_img, fH, fW); None for the blind
        twin (no camera branch). In eval mode a frame's features are the same tensor whether it is the
        current frame or a history frame, so the closed loop reuses them (vlp/eval/drive.py)."""
        if self.cfg.blind:
            return None
        B, N, _, H, W = images.shape
        x = (images.reshape(B * N, 3, H, W).float() - self.mean) / self.std  # (B*N, 3, H, W)
        if not self.cfg.images:  # the blind twin (model.images=false): the mean image, nothing of the scene
            x = torch.zeros_like(x)
        x = x.contiguous(memory_format=self.memory_format)
        return self.lift.depth_net(self.backbone(x))  # (B*N, D + C_img, fH, fW)

    def encode(self, images, intrinsics, cam2ego, can_bus=None, feats=None):
        """One keyframe per batch entry -> BEV (B, C, H, W) and depth logits (B, N, D, fH, fW).
        `feats`: the frame's `image_features(images)` when the caller has them (then the backbone is skipped)."""
        B, N, _, H, W = images.shape
        if self.cfg.blind:  # the blind twin (model.blind): no camera branch, the lifted BEV is zeros
            g = self.grid
            bev = torch.zeros(B, self.cfg.image_channels, g.bev_h, g.bev_w, device=images.device)
            depth_logits = None
        else:
            if feats is None:
                feats = self.image_features(images)
            bev, depth_logits = self.lift(feats, intrinsics, cam2ego, (H, W))  # (B, C_img, bev_h, bev_w)
        if self.cfg.bev_pos:
            g = self.grid
            bev = bev + self.bev_pos(self.bev_sine).t().reshape(1, -1, g.bev_h, g.bev_w)  # where each cell is
        if self.can_mlp is not None:
            bev = bev + self.can_mlp(can_bus.float())[:, :, None, None]  # the ego's motion, in every cell
        bev = bev.contiguous(memory_format=self.memory_format)
        return self.bev_encoder(bev), depth_logits  # (B, C, bev_h, bev_w)

    def history_bev(self, batch: dict) -> torch.Tensor:
        """The K previous keyframes' BEVs (B, K*C, H, W), without gradients and with BatchNorm in eval
        mode (VAD's obtain_history_bev). camera+ego (`align_history`): each history frame's cameras are
        moved into the current ego frame with the ego poses (`hist_T`), so its BEV is splatted aligned;
        camera-only: in its own ego frame, and no pose reaches the model. `batch["hist_feats"]`
        (B*K*N, D + C_img, fH, fW), when present: the history frames' `image_features`, computed before."""
        imgs = batch["hist_images"]  # (B, K, N, 3, H, W)
        B, K = imgs.shape[:2]
        cam2ego = batch["hist_cam2ego"]  # (B, K, N, 4, 4), each in its own ego frame
        if self.cfg.align_history:
            cam2ego = batch["hist_T"][:, :, None].float() @ cam2ego.float()  # -> the current ego frame
        can = batch["hist_can_bus"].flatten(0, 1) if self.can_mlp is not None else None
        was = self.training
        if was:
            self.eval()
        try:
            with torch.no_grad():
                h, _ = self.encode(imgs.flatten(0, 1), batch["hist_intrinsics"].flatten(0, 1), cam2ego.flatten(0, 1), can,
                                   feats=batch.get("hist_feats"))
        finally:
            if was:
                self.train(was)
        return stack_history(h, B, K)  # (B, K*C, H, W)

    def forward(self, batch: dict, keep_frame: bool = False) -> dict:
        """The outputs of the module docstring. `batch["hist_bev"]` (B, K*C, H, W), when present, is the
        history BEVs (`history_bev`'s, e.g. `stack_history` of the earlier frames' `frame_bev`: equal to
        recomputing them in eval mode where the history is not re-aligned, `align_history` off). With
        `keep_frame` the output also holds this frame's reusable parts: `frame_feats` (its
        `image_features`, None when blind) and `frame_bev` (its BEV before the temporal fusion)."""
        feats = self.image_features(batch["images"]) if keep_frame else None
        bev, depth_logits = self.encode(batch["images"], batch["intrinsics"], batch["cam2ego"], batch.get("can_bus"),
                                        feats=feats)
        frame_bev = bev
        if self.temporal is not None:
            hist = batch["hist_bev"] if "hist_bev" in batch else self.history_bev(batch)
            bev = bev + self.temporal(torch.cat([bev, hist.to(bev.dtype)], 1))  # (B, C, bev_h, bev_w)
        occ_logits = self.occ_head(bev)  # (B, K, bev_h, bev_w)
        band_feat = None
        if self.cfg.front_band:
            if self.front_band is None:  # blind: no camera branch, no band
                band_feat = bev.new_zeros(bev.shape[0], self.cfg.front_band_dim, dtype=torch.float32)
            else:
                band_feat = self.front_band(batch["front_band"])  # (B, front_band_dim)
        ego_feat, traj = self.planner(bev, batch["command"], batch.get("ego_status"), batch.get("ego_hist"),
                                      batch.get("ego_hist_mask"), batch.get("can_bus"), band_feat)  # (B, C), (B, 3, 6, 2)
        out = {"bev": bev, "ego_feat": ego_feat, "traj": traj, "occ_logits": occ_logits, "depth_logits": depth_logits}
        if band_feat is not None:
            out["band_feat"] = band_feat
        if keep_frame:
            out["frame_feats"], out["frame_bev"] = feats, frame_bev
        return out


def stack_history(h, B: int, K: int):
    """History BEVs (B*K, C, H, W), batch-major -> (B, K*C, H, W), the temporal fusion's input layout."""
    return h.reshape(B, K * h.shape[1], *h.shape[2:])


def select_command(traj, command):
    """traj (B, 3, 6, 2), command (B,) -> the GT command's waypoints (B, 6, 2)."""
    return traj[torch.arange(traj.shape[0], device=traj.device), command]


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
