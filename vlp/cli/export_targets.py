"""`export-bank --targets`: the host's ground truth of a bank's samples, read from WORK/tables.

For every sample whose ALP ego prompt is in the bank: its `lidar2ego` (samples table), each agent
with an ALP prompt in the bank (agents table: `token`, `label`, `x y z l w h yaw`, ego frame) and
each lane element with one (lanes table: `token` = `<sample>/<element>`, `kind`, `points`), and the
range the tables were built with (their manifest). Prompted = its prompt key is in the bank, so the
targets hold exactly the agents the bank has texts for. Format: `vlp/core/targets.py`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from data.tables.manifest import load_table, tables_range
from vlp.core.contracts import parse_prompt_key, prompt_key
from vlp.core.errors import VLPError
from vlp.core.targets import BOX_FIELDS, BankTargets


def bank_targets(work: Path, keys, variant: str) -> BankTargets:
    """The targets of the samples whose `alp/ego/<variant>/<token>` is among `keys` (the bank's prompt keys)."""
    keys = set(keys.to_pylist() if hasattr(keys, "to_pylist") else [str(k) for k in keys])
    parsed = [parse_prompt_key(k) for k in sorted(keys)]  # (paradigm, kind, variant, token)
    samples = [tok for par, kind, var, tok in parsed if (par, kind, var) == ("alp", "ego", variant)]
    index = {t: i for i, t in enumerate(samples)}
    x_range, y_range, _ = tables_range(work)

    s_tab = load_table(work, "samples", ["sample_token", "lidar2ego"])
    lidar2ego = np.full((len(samples), 4, 4), np.nan)
    for tok, T in zip(s_tab.column("sample_token").to_pylist(), s_tab.column("lidar2ego").to_pylist()):
        i = index.get(tok)
        if i is not None and T is not None:
            lidar2ego[i] = np.asarray(T, dtype=np.float64).reshape(4, 4)

    a_tab = load_table(work, "agents", ["token", "sample_token", "label", *BOX_FIELDS])
    a_keys = [prompt_key("alp", "fg", variant, t) for t in a_tab.column("token").to_pylist()]
    a_sample = a_tab.column("sample_token").to_pylist()
    take = [i for i, (k, s) in enumerate(zip(a_keys, a_sample)) if k in keys and s in index]
    boxes = np.stack([a_tab.column(f).to_numpy(zero_copy_only=False) for f in BOX_FIELDS], 1).astype(np.float64) \
        if a_tab.num_rows else np.zeros((0, len(BOX_FIELDS)))
    labels = a_tab.column("label").to_pylist()

    l_tab = load_table(work, "lanes", ["token", "sample_token", "kind", "points"])
    l_keys = [prompt_key("alp", "lane", variant, t) for t in l_tab.column("token").to_pylist()]
    l_sample = l_tab.column("sample_token").to_pylist()
    l_take = [i for i, (k, s) in enumerate(zip(l_keys, l_sample)) if k in keys and s in index]
    kinds = l_tab.column("kind").to_pylist()
    points = l_tab.column("points").to_pylist()

    n_fg = sum(1 for par, kind, var, _ in parsed if (par, kind, var) == ("alp", "fg", variant))
    if len(take) != n_fg:
        raise VLPError(f"{work / 'tables' / 'agents.parquet'}: {n_fg - len(take)} of the bank's {n_fg} agent prompts have no "
                       f"row in the agents table (tables rebuilt since the prompts?); rerun build-prompts, embed and export-bank")
    return BankTargets(
        samples, lidar2ego, [index[a_sample[i]] for i in take], [a_keys[i] for i in take], [labels[i] or "" for i in take],
        boxes[take] if take else np.zeros((0, len(BOX_FIELDS))), [index[l_sample[i]] for i in l_take],
        [l_keys[i] for i in l_take], [kinds[i] for i in l_take],
        [np.asarray(points[i], dtype=np.float64).reshape(-1, 2) for i in l_take], x_range, y_range)
