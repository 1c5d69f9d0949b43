"""The lanes table: dividers, ped crossings and road boundaries clipped to the build's range, per sample."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from data.tables.config import TablesConfig, fixed_list_array
from data.tables.log import BuildLog
from data.nuscenes import load_map


def lanes_table(root: Path, samples, cfg: TablesConfig, log: BuildLog):
    import pyarrow as pa

    locs = samples.column("location").to_numpy(zero_copy_only=False)
    stoks = np.asarray(samples.column("sample_token").to_pylist(), dtype=object)
    ego_t = np.asarray(samples.column("ego_translation").combine_chunks().flatten().to_numpy()).reshape(-1, 3)
    ego_yaw = samples.column("ego_yaw").to_numpy()
    parts = []
    hashes = {}
    for loc in sorted(set(locs.tolist())):
        m = load_map(root, loc)
        hashes[m.file] = m.sha256
        rows = np.flatnonzero(locs == loc)
        parts.append(_lanes_for_map(m, stoks[rows], ego_t[rows, :2], ego_yaw[rows], cfg, log))
    schema = pa.schema([("token", pa.string()), ("sample_token", pa.string()), ("element_token", pa.string()),
                        ("kind", pa.string()), ("points", pa.list_(pa.list_(pa.float32(), 2)))])
    if not parts:
        return schema.empty_table(), hashes
    return pa.concat_tables([p.cast(schema) for p in parts]), hashes


def map_elements(m, cfg: TablesConfig | None = None):
    """A map's lane elements as global LineStrings -> (geoms, kinds, element tokens, group ids).

    Boundary rings (union of road_segment and lane polygons) are cut into pieces of
    `cfg.boundary_chunk` vertices so that clipping touches only the nearby part of a long
    ring; the pieces of one ring share a group id and are merged again after clipping.
    """
    import shapely

    cfg = cfg or TablesConfig()
    geoms, kinds, toks, groups = [], [], [], []

    def add(g, kind, tok, grp):
        geoms.append(g)
        kinds.append(kind)
        toks.append(tok)
        groups.append(grp)

    gid = 0
    for layer in ("road_divider", "lane_divider"):
        for tok, xy in m.lines(layer):
            if len(xy) >= 2:
                add(shapely.linestrings(xy), layer, tok, gid)
                gid += 1
    for tok, ext, _ in m.polygons("ped_crossing"):
        if len(ext) >= 3:
            ring = np.vstack([ext, ext[:1]]) if not np.array_equal(ext[0], ext[-1]) else ext
            add(shapely.linestrings(ring), "ped_crossing", tok, gid)
            gid += 1
    polys = []
    for layer in ("road_segment", "lane"):
        for _, ext, holes in m.polygons(layer):
            if len(ext) >= 3:
                polys.append(shapely.polygons(ext, holes=[h for h in holes if len(h) >= 3] or None))
    if polys:
        arr = np.asarray(polys, dtype=object)
        bad = ~shapely.is_valid(arr)
        if bad.any():
            arr[bad] = shapely.make_valid(arr[bad])
        union = shapely.union_all(arr)
        rings = []
        for poly in shapely.get_parts(union):
            if shapely.get_type_id(poly) != 3:  # only polygons carry boundary rings
                continue
            rings.append(shapely.get_exterior_ring(poly))
            rings += list(shapely.get_interior_ring(poly, i) for i in range(shapely.get_num_interior_rings(poly)))
        step = max(2, int(cfg.boundary_chunk))
        for n, ring in enumerate(rings):
            xy = shapely.get_coordinates(ring)
            for a in range(0, len(xy) - 1, step - 1):
                seg = xy[a:a + step]
                if len(seg) >= 2:
                    add(shapely.linestrings(seg), "boundary", f"boundary-{n}", gid)
            gid += 1
    return (np.asarray(geoms, dtype=object), np.asarray(kinds, dtype=object),
            np.asarray(toks, dtype=object), np.asarray(groups, dtype=np.int64))


def _lanes_for_map(m, stoks: np.ndarray, ego_xy: np.ndarray, ego_yaw: np.ndarray, cfg: TablesConfig, log: BuildLog):
    """Clip every element near each sample to the sample's range box, vectorised over all pairs."""
    import pyarrow as pa
    import shapely

    geoms, kinds, toks, groups = map_elements(m, cfg)
    s = len(stoks)
    empty = pa.table({"token": pa.array([], pa.string()), "sample_token": pa.array([], pa.string()),
                      "element_token": pa.array([], pa.string()), "kind": pa.array([], pa.string()),
                      "points": pa.array([], pa.list_(pa.list_(pa.float32(), 2)))})
    if not len(geoms) or not s:
        return empty
    x0, x1 = cfg.x_range
    y0, y1 = cfg.y_range
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])       # (5, 2) ego frame
    c, sn = np.cos(ego_yaw), np.sin(ego_yaw)
    gx = ego_xy[:, None, 0] + c[:, None] * corners[:, 0] - sn[:, None] * corners[:, 1]  # (S, 5)
    gy = ego_xy[:, None, 1] + sn[:, None] * corners[:, 0] + c[:, None] * corners[:, 1]
    boxes = shapely.polygons(np.stack([gx, gy], axis=-1))                          # (S,)
    tree = shapely.STRtree(geoms)
    bi, gi = tree.query(boxes, predicate="intersects")                             # pairs
    if not len(bi):
        return empty
    shapely.prepare(boxes)
    inside = shapely.contains_properly(boxes[bi], geoms[gi])                       # (P,) no clipping needed
    clipped = geoms[gi].copy()                                                     # (P,)
    cut = ~inside
    clipped[cut] = shapely.intersection(geoms[gi[cut]], boxes[bi[cut]])
    # merge the clipped parts of each (sample, group): boundary pieces and crossing outlines
    part, pidx = shapely.get_parts(clipped, return_index=True)
    is_line = shapely.get_type_id(part) == 1
    part, pidx = part[is_line], pidx[is_line]
    key = bi[pidx] * (int(groups.max()) + 1) + groups[gi[pidx]]
    uk, inv = np.unique(key, return_inverse=True)
    srt = np.argsort(inv, kind="stable")
    part, pidx, inv = part[srt], pidx[srt], inv[srt]
    n_parts = np.bincount(inv, minlength=len(uk))
    merged = np.empty(len(uk), dtype=object)
    single = n_parts[inv] == 1
    merged[inv[single]] = part[single]
    multi_g = np.flatnonzero(n_parts > 1)
    if len(multi_g):  # groups clipped into several parts: join the parts that touch
        sel = ~single
        _, local_idx = np.unique(inv[sel], return_inverse=True)
        merged[multi_g] = shapely.line_merge(shapely.multilinestrings(part[sel], indices=local_idx), directed=True)
    piece, midx = shapely.get_parts(merged, return_index=True)
    is_line = (shapely.get_type_id(piece) == 1) & (shapely.length(piece) > 1e-6)
    piece, midx = piece[is_line], midx[is_line]
    # representative pair of each group -> sample, element token, kind
    first_pair = np.zeros(len(uk), dtype=np.int64)
    first_pair[inv] = pidx
    b_of = bi[first_pair][midx]
    g_of = gi[first_pair][midx]
    # piece number within its group
    grp = midx
    starts = np.r_[0, np.flatnonzero(np.diff(grp)) + 1]
    nth = np.arange(len(grp)) - np.repeat(starts, np.diff(np.r_[starts, len(grp)]))
    coords, cidx = shapely.get_coordinates(piece, return_index=True)             # (M, 2)
    bb = b_of[cidx]
    dx, dy = coords[:, 0] - ego_xy[bb, 0], coords[:, 1] - ego_xy[bb, 1]
    cc, ss = c[bb], sn[bb]
    local = np.stack([cc * dx + ss * dy, -ss * dx + cc * dy], axis=1).astype(np.float32)
    local[:, 0] = np.clip(local[:, 0], x0, x1)  # remove 1e-12 overshoot from the rotation
    local[:, 1] = np.clip(local[:, 1], y0, y1)
    offsets = np.r_[0, np.cumsum(np.bincount(cidx, minlength=len(piece)))].astype(np.int32)
    pts = pa.ListArray.from_arrays(pa.array(offsets), fixed_list_array(local, 2))
    etok = [t if k == 0 else f"{t}#{k}" for t, k in zip(toks[g_of].tolist(), nth.tolist())]
    st = stoks[b_of].tolist()
    return pa.table({
        "token": pa.array([f"{a}/{b}" for a, b in zip(st, etok)], pa.string()),
        "sample_token": pa.array(st, pa.string()),
        "element_token": pa.array(etok, pa.string()),
        "kind": pa.array(kinds[g_of].tolist(), pa.string()),
        "points": pts,
    })
