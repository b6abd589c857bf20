"""A milliFlow-format release made from a shard folder, for tests and benchmarks: the
real importer (``mmflow import-milliflow``) then reads it as it would read the release."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..shards import ShardDataset

#: The synthetic radar's power (dB-like, about 90-150) over this gives an intensity of
#: order one, the range of milliFlow's Vayyar intensity column.
POWER_PER_INTENSITY = 150.0
#: mmBody's coarse classes (head, torso, left_arm, right_arm, left_leg, right_leg) as
#: milliFlow's labels (r_arm 0, l_arm 1, r_leg 2, l_leg 3, body 4): head and torso are body.
COARSE_TO_MILLIFLOW = np.array([4, 4, 1, 0, 3, 2])


def write_fixture(shards, out_root: Path | str, max_points: int = 100, seed: int = 0) -> Path:
    """A milliFlow-format folder made from a shard folder (for tests and benchmarks):
    sparse clouds of at most ``max_points``, intensity from power, labels from the coarse
    parts, a mask column in training files, target positions in ``gt``."""

    ds = ShardDataset(shards)
    rng = np.random.default_rng(seed)
    out_root = Path(out_root)
    for i in range(len(ds)):
        s, meta = ds[i], ds.samples[i]
        if len(s["pc1"]) == 0 or len(s["pc2"]) == 0:
            continue
        split = meta["split"]
        person, clip = meta["sequence"].replace("/", "-"), "clip_0"
        n1 = rng.permutation(len(s["pc1"]))[:max_points]
        n2 = rng.permutation(len(s["pc2"]))[:max_points]
        labels = COARSE_TO_MILLIFLOW[s["part_coarse"][n1]]
        pc1 = np.column_stack([s["pc1"][n1], s["feat1"][n1, 1] / POWER_PER_INTENSITY, labels])
        if split == "train":
            pc1 = np.column_stack([pc1, (~s["flow_valid"][n1]).astype(float)])
        pc2 = np.column_stack([s["pc2"][n2], s["feat2"][n2, 1] / POWER_PER_INTENSITY])
        gt = s["pc1"][n1] + s["flow"][n1]
        d = out_root / split / person / clip
        d.mkdir(parents=True, exist_ok=True)
        (d / f"sample_{s['k']}.json").write_text(
            json.dumps({"pc1": pc1.tolist(), "pc2": pc2.tolist(), "gt": gt.tolist()})
        )
    return out_root
