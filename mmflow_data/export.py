"""Exports of shard folders to other projects' sample formats, laid out as those
projects' own loaders read them.

``diff-json``: the DiFF authors' trainer builds its dataset from a root and a partition
(``train`` or ``test``), lists the folders directly under ``root/<partition>`` and reads
every ``*.json`` one level down. So a sample goes to
``DEST/<split>/<flat sequence id>/frame_K.json``, the sequence id's ``/`` replaced by
``-`` (``test/lab1/sequence_0`` -> ``test-lab1-sequence_0``). Each file holds ``pc1``
(the six raw radar columns x, y, z, colour, velocity, power of frame K's crop), ``pc2``
(frame K+1's) and ``gt_flow`` (N x 3, metres per frame). Points whose part transform is
invalid have no ground truth and are left out unless ``keep_invalid``.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from .errors import UserError
from .io import LOCK_FILE, OutputFolder, atomic_write

EXPORT_FORMATS = ("diff-json", "opensceneflow")


def flat_id(sequence: str) -> str:
    """A sequence id as one folder or file name: ``/`` becomes ``-``."""
    return sequence.replace("/", "-")


def prepare_destination(out: OutputFolder, overwrite: bool) -> None:
    """Refuse a DEST that holds anything but our lock, unless ``overwrite`` (then clear it)."""
    existing = [p for p in out.out_dir.iterdir() if p.name != LOCK_FILE]
    if existing and not overwrite:
        raise UserError(f"{out.out_dir}: not empty ({len(existing)} entries, e.g. {existing[0].name}); "
                        "pass --overwrite to replace its contents")
    for p in existing:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def _raw_columns(seq, k: int, rows: np.ndarray, xyz: np.ndarray, feat: np.ndarray) -> np.ndarray:
    """The six raw columns of ``rows`` of raw frame K of ``seq`` (a raw ``Sequence``) when
    the raw file is still there, else rebuilt from the shard (colour column 0: the shard
    does not keep it)."""
    from .mmbody import MmBodyError

    try:
        return seq.radar(k).raw[rows]
    except (MmBodyError, IndexError):
        return np.column_stack([xyz, np.zeros(len(xyz)), feat])


def export_diff_json(out_dir: Path, dest: Path, overwrite: bool = False, keep_invalid: bool = False,
                     progress: bool = True) -> dict:
    """Write every sample of ``out_dir`` as DiFF JSON under ``dest`` (see the module);
    returns the number of samples and points written and left out, per partition."""
    from tqdm import tqdm

    from .mmbody import Sequence
    from .shards import ShardDataset

    ds = ShardDataset(out_dir)
    counts: dict[str, int] = {}
    dropped = 0
    sources: dict[str, Sequence] = {}  # shard file -> its raw sequence, listed once
    with OutputFolder(dest, source=out_dir, command="mmflow export") as out:
        prepare_destination(out, overwrite)
        for i in tqdm(range(len(ds)), desc="export", unit="sample", disable=not progress):
            s, meta = ds[i], ds.samples[i]
            if meta["file"] not in sources:
                sources[meta["file"]] = Sequence("export", Path(ds.attrs(i)["source_path"]))
            src = sources[meta["file"]]
            keep = np.ones(len(s["pc1"]), bool) if keep_invalid else np.asarray(s["flow_valid"], bool)
            dropped += int((~keep).sum())
            pc1 = _raw_columns(src, s["k"], s.get("raw_index", np.zeros(0, int)), s["pc1"], s["feat1"])[keep]
            pc2 = _raw_columns(src, s["k"] + 1, s.get("raw_index2", np.zeros(0, int)), s["pc2"], s["feat2"])
            flow = np.where(np.asarray(s["flow_valid"], bool)[:, None], s["flow"], 0.0)[keep]
            target = out.path(meta["split"], flat_id(meta["sequence"]), f"frame_{s['k']}.json")
            atomic_write(target, json.dumps({"pc1": pc1.tolist(), "pc2": np.asarray(pc2).tolist(),
                                             "gt_flow": flow.astype(float).tolist()}))
            counts[meta["split"]] = counts.get(meta["split"], 0) + 1
    return {"samples": counts, "points_left_out": dropped, "dest": str(Path(dest))}


# ----------------------------------------------------------------------------- OpenSceneFlow
#: OpenSceneFlow's category index of a pedestrian: its table is 'NONE' = 0, then the
#: Argoverse 2 annotation categories in their listed (alphabetical) order from 1, where
#: PEDESTRIAN is the 17th.
OSF_PEDESTRIAN = 17
#: Frame keys are nanosecond timestamps written with this many digits (zero-padded), so
#: that comparing key strings, as their loader does, orders frames as numbers.
TIMESTAMP_DIGITS = 19
#: Our radar frame (X right, Y depth, Z up) to theirs (x forward, y left, z up): a proper
#: rotation, x' = Y, y' = -X, z' = Z.
TO_OSF_AXES = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def timestamp_key(k: int, fps: float) -> str:
    """Frame K's key: K / fps seconds in ns, zero-padded to TIMESTAMP_DIGITS."""
    return f"{int(round(k * 1e9 / fps)):0{TIMESTAMP_DIGITS}d}"


def scene_runs(ks: list[int], has_flow: list[bool]) -> list[list[int]]:
    """Frames (ascending K) cut into runs of consecutive, linked frames: a run ends after
    frame K when K+1 is missing or K has no flow to K+1 (e.g. milliFlow's separate pairs)."""
    runs, cur = [], []
    for i, k in enumerate(ks):
        cur.append(k)
        nxt = ks[i + 1] if i + 1 < len(ks) else None
        if nxt != k + 1 or not has_flow[i]:
            runs.append(cur)
            cur = []
    return [r for r in runs if len(r) >= 2]


def _osf_frame(group, fr: dict) -> bool:
    """One frame group in OpenSceneFlow's layout; True when it carries flow."""
    n = len(fr["points"])
    vel = fr["velocity"] if "velocity" in fr else np.zeros(n)
    lidar = np.column_stack([fr["points"] @ TO_OSF_AXES.T, vel, fr["power"]]).astype(np.float32)
    group.create_dataset("lidar", data=lidar)
    group.create_dataset("ground_mask", data=np.zeros(n, bool))
    group.create_dataset("pose", data=np.eye(4))
    if "flow" not in fr:
        return False
    valid = np.asarray(fr["flow_valid"], bool)
    group.create_dataset("ego_motion", data=np.eye(4))
    group.create_dataset("flow", data=(np.where(valid[:, None], fr["flow"], 0.0) @ TO_OSF_AXES.T).astype(np.float32))
    group.create_dataset("flow_is_valid", data=valid)
    group.create_dataset("flow_category_indices", data=np.full(n, OSF_PEDESTRIAN, np.uint8))
    group.create_dataset("flow_instance_id", data=np.ones(n, np.int16))
    return True


def _osf_scene(out: OutputFolder, split: str, scene: str, sf, run: list[int], fps: float) -> tuple[list, list]:
    """Write one scene file; its index rows (all frames, frames with flow)."""
    from .shards import hdf5_bytes

    total, flow = [], []

    def fill(f) -> None:
        for j, k in enumerate(run):
            key = timestamp_key(k, fps)
            fr = sf.frame(k)
            if j == len(run) - 1:
                fr.pop("flow", None)  # the run's last frame: its K+1 is not in this scene
            if _osf_frame(f.create_group(key), fr):
                flow.append([scene, key])
            total.append([scene, key])

    atomic_write(out.path(split, f"{scene}.h5"), hdf5_bytes(fill))
    return total, flow


def export_opensceneflow(out_dir: Path, dest: Path, overwrite: bool = False, progress: bool = True) -> dict:
    """Write ``out_dir`` in OpenSceneFlow's layout: ``DEST/<split>/<scene>.h5`` with one
    group per frame keyed by a fixed-width timestamp, and ``index_total.pkl`` /
    ``index_flow.pkl`` per split (lists of [scene, timestamp string]). Axes are rotated
    into theirs (x forward, y left, z up); velocity and power are lidar columns 3 and 4."""
    import pickle

    from tqdm import tqdm

    from .shards import ShardDataset, ShardFile

    ds = ShardDataset(out_dir)
    files = sorted({(s["split"], s["file"], s["sequence"]) for s in ds.samples})
    index: dict[str, tuple[list, list]] = {}
    with OutputFolder(dest, source=out_dir, command="mmflow export") as out:
        prepare_destination(out, overwrite)
        for split, rel, sequence in tqdm(files, desc="export", unit="shard", disable=not progress):
            sf = ShardFile(Path(out_dir) / rel)
            try:
                fps = float(sf.h5.attrs.get("fps", 10.0))
                total, flow = index.setdefault(split, ([], []))
                for run in scene_runs([int(k) for k in sf.ks], [bool(h) for h in sf.has_flow]):
                    scene = f"{flat_id(sequence).replace('.', '_')}-k{run[0]}"
                    t, fl = _osf_scene(out, split, scene, sf, run, fps)
                    total += t
                    flow += fl
            finally:
                sf.close()
        for split, (total, flow) in index.items():
            atomic_write(out.path(split, "index_total.pkl"), pickle.dumps(total))
            atomic_write(out.path(split, "index_flow.pkl"), pickle.dumps(flow))
    return {"samples": {s: len(fl) for s, (_, fl) in index.items()}, "points_left_out": 0, "dest": str(Path(dest))}


def export(out_dir: Path, dest: Path, fmt: str, overwrite: bool = False, keep_invalid: bool = False,
           progress: bool = True) -> dict:
    """Export ``out_dir`` to ``dest`` in ``fmt`` (one of EXPORT_FORMATS)."""
    if fmt == "diff-json":
        return export_diff_json(out_dir, dest, overwrite, keep_invalid, progress)
    if fmt == "opensceneflow":
        return export_opensceneflow(out_dir, dest, overwrite, progress)
    raise UserError(f"--format {fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")
