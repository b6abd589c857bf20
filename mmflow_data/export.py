"""Exports of shard folders to other projects' sample formats."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .io import atomic_write


def export_diff_json(out_dir: Path, dest: Path) -> int:
    """Write one JSON per sample, ``DEST/{split}/<sequence>/frame_K.json`` with ``pc1`` (the
    six raw radar columns: x, y, z, colour, velocity, power), ``pc2`` and ``gt_flow``."""
    from .mmbody import read_radar
    from .shards import ShardDataset

    ds = ShardDataset(out_dir)
    n = 0
    for i in range(len(ds)):
        s, meta = ds[i], ds.samples[i]
        a = ds.attrs(i)
        src = Path(a["source_path"])

        def raw_rows(k, idx):
            p = src / "radar" / f"frame_{k}.npy"
            if p.is_file():
                return read_radar(p).raw[idx]
            return None

        g1 = raw_rows(s["k"], s["raw_index"])
        if g1 is None:  # raw gone: rebuild the columns we store (colour column unknown -> 0)
            g1 = np.column_stack([s["pc1"], np.zeros(len(s["pc1"])), s["feat1"]])
        pc2 = np.column_stack([s["pc2"], np.zeros(len(s["pc2"])), s["feat2"]])
        g2 = raw_rows(s["k"] + 1, s["raw_index2"])
        pc2 = g2 if g2 is not None else pc2
        target = Path(dest) / meta["split"] / meta["sequence"] / f"frame_{s['k']}.json"
        atomic_write(target, json.dumps({"pc1": np.asarray(g1).tolist(), "pc2": np.asarray(pc2).tolist(),
                                         "gt_flow": s["flow"].astype(float).tolist()}))
        n += 1
    return n
