"""``ShardDataset``: the pair samples of a shard folder, the one reader every model uses."""

from __future__ import annotations

import copy
import os
from collections import Counter
from pathlib import Path

from .index import index_problem, load_index
from .read import ShardFile, read_attrs, window_frame
from .schema import ALL_FIELDS, ShardAttrs, ShardError, point_features


class ShardDataset:
    """Pair samples of a shard folder, optionally one split. ``len()`` and ``ds[i]``.

    A sample is a dict of numpy arrays: pc1 (N, 3), pc2 (M, 3), feat1 (N, 2) and
    feat2 (M, 2) as [velocity m/s, power], flow (N, 3), flow_valid (N,), prior_radial
    and prior_doppler (N, 3), part and part_coarse (N,), part_transforms (P, 4, 4),
    part_valid (P,), raw_index / raw_index2 (rows in the raw frames K and K+1) where the
    source has them, plus 'sequence' and 'k'. Files open lazily, once per process;
    ``in_memory`` holds each file's datasets decoded in memory from its first use on
    (training reads every frame many times; see ``diff_model.data.pairs.IN_MEMORY_LIMIT_BYTES``).
    With ``window_offsets`` a sample also holds ``window``: the frames K + o of its
    sequence (``ShardFile.window``), for models that look at more than the pair.
    """

    def __init__(
        self,
        out_dir: Path | str,
        split: str | None = None,
        in_memory: bool = False,
        window_offsets: tuple[int, ...] = (),
    ):
        self.out_dir = Path(out_dir)
        self.in_memory = in_memory
        self.window_offsets = tuple(window_offsets)
        index = load_index(self.out_dir)
        self.samples = [s for s in index["samples"] if split is None or s["split"] == split]
        self.splits = dict(Counter(s["split"] for s in index["samples"]))  # every split's pairs, in index order
        self.split = split
        self._files: dict[str, object] = {}
        self._pid = os.getpid()
        self._by_file: dict[str, list[dict]] = {}
        for smp in index["samples"]:
            self._by_file.setdefault(smp["file"], []).append(smp)

    def with_window(self, window_offsets: tuple[int, ...]) -> "ShardDataset":
        """This dataset, its samples also holding the frames K + o of ``window_offsets``:
        a copy (this one is left as it is) that shares the open files, so that shards held
        in memory are not read twice."""
        out = copy.copy(self)
        out.window_offsets = tuple(window_offsets)
        return out

    def check_index(self) -> None:
        """Open every shard file of the samples, so that an index that does not describe
        its files (another sequence or split, a pair or point count the file does not hold)
        is a ShardError now, before anything trusts its counts."""
        for rel in dict.fromkeys(s["file"] for s in self.samples):
            self._file(rel)

    def __len__(self) -> int:
        return len(self.samples)

    def _file(self, rel: str) -> ShardFile:
        if os.getpid() != self._pid:  # a forked worker must not share HDF5 handles
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(rel)
        if f is None:
            f = ShardFile(self.out_dir / rel, self.in_memory)
            problem = index_problem(f, self._by_file[rel])
            if problem:
                f.close()
                raise ShardError(f"{self.out_dir / rel}: {problem}; re-run 'mmflow prepare' to rebuild the index")
            self._files[rel] = f
        return f

    def attrs(self, i: int = 0) -> ShardAttrs:
        """The file attributes of sample ``i``'s shard."""
        return read_attrs(self.out_dir / self.samples[i]["file"])

    @property
    def has_doppler(self) -> bool:
        """Whether the shards carry measured Doppler (velocity and prior_doppler)."""
        return self.attrs().has_doppler if self.samples else False

    def __getitem__(self, i: int) -> dict:
        s = self.samples[i]
        f = self._file(s["file"])
        g = f.frame(s["k"])
        with_next = 1 in self.window_offsets  # frame K + 1 is also in the window: read its labels with it
        h = f.frame(s["k"] + 1, ("points", "velocity", "power", "raw_index") + (("part",) if with_next else ()))
        out = {
            "pc1": g.pop("points"),
            "pc2": h["points"],
            "feat1": point_features(g),
            "feat2": point_features(h),
            "sequence": s["sequence"],
            "k": s["k"],
        }
        for name in ALL_FIELDS:
            if name not in ("velocity", "power") and name in g:
                out[name] = g[name]
        if "raw_index" in h:
            out["raw_index2"] = h["raw_index"]
        if self.window_offsets:
            out["window"] = f.window(s["k"], [o for o in self.window_offsets if o != 1])
            if with_next and len(h["points"]):  # frame K + 1 as read for pc2, not read again
                out["window"][1] = window_frame(h, out["feat2"])
        return out

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}
