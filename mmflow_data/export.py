"""Exports of shard folders to other projects' sample formats, laid out as those
projects' own loaders (and their train and eval scripts) read them.

Every export writes three partitions where the source allows: ``train``, ``val`` and
``test``. ``val`` is the source's own val split when it has one (milliFlow's release),
else a seeded choice of whole train sequences (``carve_val``; never a test sequence).
``--partition SPLIT=NAME`` renames a partition's folder, e.g. ``test=val`` for
OpenSceneFlow's ``eval.py``, which scores the ``val`` data mode.

``diff-json``: the DiFF authors' trainer builds its dataset from a root and a partition,
lists the folders directly under ``root/<partition>`` and reads every ``*.json`` one
level down, sorted by the number after the first ``_``. So a sample goes to
``DEST/<partition>/<flat sequence id>/frame_K.json``, the id's ``/`` replaced by ``-``.
Each file holds ``pc1`` (the six raw radar columns x, y, z, colour, velocity, power of
frame K's crop), ``pc2`` (frame K+1's) and ``gt_flow`` (N x 3, metres per frame). Points
whose part transform is invalid have no ground truth and are left out unless
``keep_invalid``.

``opensceneflow``: ``DEST/<partition>/<scene>.h5`` (see ``export_opensceneflow``).

``milliflow``: milliFlow's release layout, ``DEST/<partition>/<person>/<clip>/<name>.json``
with ``pc1`` (x, y, z, intensity, label 0-4, loss mask), ``pc2`` (x, y, z, intensity)
and ``gt`` (the target positions p + s). Read by milliFlow's ``ClipDataset``, by the DiFF
authors' milliFlow loader, and by our ``import-milliflow``.

Beside the partitions, ``manifest.json`` and ``README.md`` say what was exported from
where, with which axes and units, what was left out, and the target's loader call.
"""

from __future__ import annotations

import functools
import json
import math
import pickle
import re
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .errors import UserError
from .files import LOCK_FILE, OutputFolder, atomic_write, remove_output, safe_relative
from .manifest import PartitionCount, build_manifest, render_readme
from .milliflow import LABEL_NAMES
from .mmbody import MmBodyError, Sequence, is_sequence_folder
from .shards import INDEX_FILE, ShardAttrs, ShardDataset, ShardFile, hdf5_bytes, raw_sources, read_attrs

EXPORT_FORMATS = ("diff-json", "opensceneflow", "milliflow")
#: The partitions a target project's shipped configs expect.
PARTITIONS = ("train", "val", "test")
MANIFEST_FILE = "manifest.json"


@dataclass(frozen=True)
class ExportConfig:
    """How an export is laid out. ``partitions``: (our split, folder name) renames."""

    fmt: str = field(default="diff-json", metadata={"help": "Target format"})
    overwrite: bool = field(default=False, metadata={"help": "Replace the contents of a non-empty DEST"})
    keep_invalid: bool = field(
        default=False,
        metadata={"help": "diff-json: keep points without valid ground truth (with zero flow); left out by default"},
    )
    partitions: tuple[tuple[str, str], ...] = ()
    val_fraction: float = field(
        default=0.1,
        metadata={
            "help": "Share of the train sequences held out as the val partition when the shards have no val split "
            "(seeded; at least 1, never a test sequence; 0: no val partition)"
        },
    )
    val_seed: int = field(default=0, metadata={"help": "Seed of the choice of val sequences"})
    from_shards: bool = field(
        default=False,
        metadata={"help": "diff-json: write the shards' own columns (colour 0) instead of rereading the raw rows"},
    )


def config_default(name: str):
    """The dataclass default of an ExportConfig field (the CLI reads its defaults here)."""
    return ExportConfig.__dataclass_fields__[name].default


def config_help(name: str) -> str:
    return ExportConfig.__dataclass_fields__[name].metadata["help"]


def flat_id(sequence: str) -> str:
    """A sequence id as one folder or file name: ``/`` becomes ``-``."""
    return sequence.replace("/", "-")


# ----------------------------------------------------------------------------- partitions
def carve_val(train_sequences: list[str], fraction: float, seed: int) -> list[str]:
    """The train sequences held out as ``val``: the ids sorted, permuted by
    ``numpy.random.default_rng(seed)``, the first ceil(fraction x n) of them (at least 1,
    at most n - 1). Empty when ``fraction`` is 0."""
    if not 0 <= fraction < 1 or not math.isfinite(fraction):
        raise UserError(f"--val-fraction {fraction}: expected a share in [0, 1)")
    seqs = sorted(train_sequences)
    if fraction == 0:
        return []
    if len(seqs) < 2:
        raise UserError(
            f"--val-fraction {fraction}: the train split has {len(seqs)} sequence(s), so none can be "
            "held out for val; pass --val-fraction 0 or name one with --partition"
        )
    n_val = min(len(seqs) - 1, max(1, math.ceil(fraction * len(seqs))))
    order = np.random.default_rng(seed).permutation(len(seqs))
    return sorted(seqs[i] for i in order[:n_val])


def parse_partition(text: str) -> tuple[str, str]:
    """``SPLIT=NAME`` -> (split, folder name); UserError naming the option otherwise."""
    split, sep, name = text.partition("=")
    if not sep or not split or not name or "/" in name:
        raise UserError(f"--partition {text!r}: expected SPLIT=NAME, e.g. test=val (NAME one folder name)")
    safe_relative(name, "--partition folder name")
    return split, name


def plan_partitions(samples: list[dict], cfg: ExportConfig) -> tuple[dict[str, str], dict]:
    """The folder of every sequence, and a description of the rule for the manifest."""
    split_of = {s["sequence"]: s["split"] for s in samples}
    has_val = "val" in split_of.values()
    carved = (
        [] if has_val else carve_val([q for q, sp in split_of.items() if sp == "train"], cfg.val_fraction, cfg.val_seed)
    )
    part_of = {q: ("val" if q in carved else sp) for q, sp in split_of.items()}
    rename = dict(cfg.partitions)
    twice = sorted(split for split, n in Counter(split for split, _ in cfg.partitions).items() if n > 1)
    if twice:
        given = ", ".join(f"{s}={n}" for s, n in cfg.partitions if s == twice[0])
        raise UserError(f"--partition: partition {twice[0]!r} is given more than once ({given}); give it once")
    present = set(part_of.values())
    for split in rename:
        if split not in present:
            raise UserError(
                f"--partition {split}={rename[split]}: the export has no partition {split!r} "
                f"(it has {', '.join(sorted(present))})"
            )
    folder_of = {p: rename.get(p, p) for p in present}
    clash = [f for f in set(folder_of.values()) if list(folder_of.values()).count(f) > 1]
    if clash:
        both = sorted(p for p, f in folder_of.items() if f == clash[0])
        raise UserError(
            f"--partition: partitions {' and '.join(both)} would both be written to folder "
            f"{clash[0]!r}; rename one (or pass --val-fraction 0)"
        )
    rule = {
        "val": "the source's own val split"
        if has_val
        else (
            f"train sequences held out by carve_val(fraction={cfg.val_fraction}, seed={cfg.val_seed})"
            if carved
            else "none"
        ),
        "val_sequences": carved,
        "folders": folder_of,
    }
    return {q: folder_of[p] for q, p in part_of.items()}, rule


def prepare_destination(out: OutputFolder, overwrite: bool) -> None:
    """Refuse a DEST that holds anything but our lock, unless ``overwrite`` (then clear it)."""
    existing = [p for p in out.out_dir.iterdir() if p.name != LOCK_FILE]
    if existing and not overwrite:
        raise UserError(
            f"{out.out_dir}: not empty ({len(existing)} entries, e.g. {existing[0].name}); "
            "pass --overwrite to replace its contents"
        )
    for p in existing:
        remove_output(p)


@dataclass(frozen=True)
class ExportJob:
    """What every format's writer works from: the shards, each sequence's partition
    folder, each shard file's attributes (read once), the destination and the options."""

    ds: ShardDataset
    folder_of: dict
    attrs_of: dict
    out: OutputFolder
    cfg: ExportConfig
    progress: bool

    def shard_files(self) -> list[tuple[str, str]]:
        """(shard file, sequence) of every shard with samples, in file order."""
        return sorted({(s["file"], s["sequence"]) for s in self.ds.samples})


def refuse_shared_names(job: "ExportJob", name_of, fmt: str) -> None:
    """UserError naming both sequences when two of them would be written under one name in
    one partition (``name_of``: the format's folder or scene name of a sequence), so that an
    export never merges two sources into one."""
    seen: dict[tuple[str, str], str] = {}
    for _, sequence in job.shard_files():
        key = (job.folder_of[sequence], name_of(sequence))
        first = seen.setdefault(key, sequence)
        if first != sequence:
            raise UserError(
                f"--format {fmt}: sequences {first!r} and {sequence!r} would both be written as "
                f"{key[1]!r} in partition {key[0]}; rename one of them, or export them apart"
            )


def osf_scene_stem(sequence: str) -> str:
    """The OpenSceneFlow scene name of a sequence, before its run's ``-k<K>``: its flat id
    with '.' as '_' (their loader splits scene names at dots)."""
    return flat_id(sequence).replace(".", "_")


def sample_json(target: Path, content: dict, where: str) -> None:
    """One JSON sample, written atomically; values that are not finite are refused (JSON
    has no such numbers, and every reader would choke on ``NaN`` or ``Infinity``)."""
    try:
        text = json.dumps({k: np.asarray(v).tolist() for k, v in content.items()}, allow_nan=False)
    except ValueError:
        raise UserError(f"{where}: holds NaN or inf; re-run 'mmflow prepare' on its raw data") from None
    atomic_write(target, text)


# ----------------------------------------------------------------------------- diff-json
#: How far (m) a raw row's position may be from the shard's float32 copy of it: float32's
#: rounding at the radar's 10 m range is about 1e-6 m.
RAW_MATCH_TOLERANCE_M = 1e-5


def _raw_columns(seq, k: int, rows: np.ndarray, xyz: np.ndarray, feat: np.ndarray) -> np.ndarray:
    """The six raw columns of ``rows`` of raw frame K of ``seq`` (a raw ``Sequence``) when
    the raw file is still there, else rebuilt from the shard (colour column 0: the shard
    does not keep it). UserError when the raw rows no longer hold the shard's points (the
    raw data changed after prepare)."""
    if seq is not None and len(rows) == len(xyz):
        try:
            raw = seq.radar(k).raw[rows]
        except (MmBodyError, IndexError):
            raw = None
        if raw is not None:
            if len(raw) and np.abs(raw[:, :3] - xyz).max() > RAW_MATCH_TOLERANCE_M:
                raise UserError(
                    f"{seq.radar_path(k)}: its rows no longer hold the shard's points (the raw data "
                    "changed after prepare); re-run 'mmflow prepare', or pass --from-shards to export "
                    "the shards' own columns"
                )
            return raw
    return np.column_stack([xyz, np.zeros(len(xyz)), feat])


#: The ground truth's confidence per return (``mmflow_data.confidence``), exported with
#: the flow where the shards hold it.
CONFIDENCE_FIELDS = ("gt_error_bound_m", "label_margin_m")


def write_diff_json(job: ExportJob) -> dict:
    refuse_shared_names(job, flat_id, "diff-json")
    ds, cfg = job.ds, job.cfg
    counts: dict[str, PartitionCount] = {}
    sources: dict[str, Sequence | None] = {}  # shard file -> its raw sequence, listed once
    for i in tqdm(range(len(ds)), desc="export", unit="sample", disable=not job.progress):
        s, meta = ds[i], ds.samples[i]
        if meta["file"] not in sources:
            attrs = job.attrs_of[meta["file"]]
            source = Path(attrs.source_path)
            sources[meta["file"]] = (
                Sequence("export", source)
                if not cfg.from_shards and is_sequence_folder(source) and attrs.source_format == "mmbody"
                else None
            )
        src = sources[meta["file"]]
        valid = np.asarray(s["flow_valid"], bool)
        keep = np.ones(len(valid), bool) if cfg.keep_invalid else valid
        pc1 = _raw_columns(src, s["k"], s.get("raw_index", np.zeros(0, int)), s["pc1"], s["feat1"])[keep]
        pc2 = _raw_columns(src, s["k"] + 1, s.get("raw_index2", np.zeros(0, int)), s["pc2"], s["feat2"])
        flow = np.where(valid[:, None], s["flow"], 0.0)[keep]
        part = job.folder_of[meta["sequence"]]
        content = {"pc1": pc1, "pc2": pc2, "gt_flow": flow.astype(float)}
        for name in CONFIDENCE_FIELDS:  # beside DiFF's own keys, which its loader reads by name
            if name in s:
                content[name] = np.asarray(s[name], float)[keep]
        sample_json(
            job.out.path(part, flat_id(meta["sequence"]), f"frame_{s['k']}.json"),
            content,
            f"{meta['file']} frame {s['k']}",
        )
        counts.setdefault(part, PartitionCount()).add(
            meta["sequence"], int(keep.sum()), int((~keep).sum()), flow, valid[keep]
        )
    return counts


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
    """One frame group in OpenSceneFlow's layout, every float float32 as their extractors
    write it; True when it carries flow."""
    n = len(fr["points"])
    vel = fr["velocity"] if "velocity" in fr else np.zeros(n)
    lidar = np.column_stack([fr["points"] @ TO_OSF_AXES.T, vel, fr["power"]]).astype(np.float32)
    group.create_dataset("lidar", data=lidar)
    group.create_dataset("ground_mask", data=np.zeros(n, bool))
    group.create_dataset("pose", data=np.eye(4, dtype=np.float32))
    if "label_margin_m" in fr:  # this project's confidence fields, beside OpenSceneFlow's own (its reader skips them)
        group.create_dataset("label_margin_m", data=np.asarray(fr["label_margin_m"], np.float32))
    if "flow" not in fr:
        return False
    if "gt_error_bound_m" in fr:
        group.create_dataset("gt_error_bound_m", data=np.asarray(fr["gt_error_bound_m"], np.float32))
    valid = np.asarray(fr["flow_valid"], bool)
    group.create_dataset("ego_motion", data=np.eye(4, dtype=np.float32))
    group.create_dataset("flow", data=(np.where(valid[:, None], fr["flow"], 0.0) @ TO_OSF_AXES.T).astype(np.float32))
    group.create_dataset("flow_is_valid", data=valid)
    group.create_dataset("flow_category_indices", data=np.full(n, OSF_PEDESTRIAN, np.uint8))
    group.create_dataset("flow_instance_id", data=np.ones(n, np.int16))
    return True


def _osf_scene(out: OutputFolder, part: str, scene: str, sf: ShardFile, run: list[int], fps: float, counted):
    """Write one scene file; its index rows (all frames, frames with flow). ``counted(n,
    left_out, flow, valid)`` is told of every pair written."""
    total, flow = [], []

    def fill(f) -> None:
        for j, k in enumerate(run):
            key = timestamp_key(k, fps)
            fr = sf.frame(k)
            if j == len(run) - 1:
                fr.pop("flow", None)  # the run's last frame: its K+1 is not in this scene
            elif not np.isfinite(fr["flow"]).all() or not np.isfinite(fr["points"]).all():
                raise UserError(f"{sf.path} frame {k}: holds NaN or inf; re-run 'mmflow prepare' on its raw data")
            if _osf_frame(f.create_group(key), fr):
                flow.append([scene, key])
                counted(len(fr["points"]), 0, fr["flow"], fr["flow_valid"])
            total.append([scene, key])

    atomic_write(out.path(part, f"{scene}.h5"), hdf5_bytes(fill))
    return total, flow


def write_opensceneflow(job: ExportJob) -> dict:
    """``DEST/<partition>/<scene>.h5`` with one group per frame keyed by a fixed-width
    timestamp; ``index_total.pkl``, ``index_flow.pkl`` and ``index_eval.pkl`` (every
    frame with flow, so that their evaluation scores every pair) per partition. Axes are
    rotated into theirs (x forward, y left, z up); velocity and power are lidar columns 3
    and 4."""
    refuse_shared_names(job, osf_scene_stem, "opensceneflow")
    index: dict[str, tuple[list, list]] = {}
    counts: dict[str, PartitionCount] = {}
    for rel, sequence in tqdm(job.shard_files(), desc="export", unit="shard", disable=not job.progress):
        part = job.folder_of[sequence]
        fps = float(job.attrs_of[rel].fps or 0)
        if not (np.isfinite(fps) and fps > 0):
            raise UserError(
                f"{job.ds.out_dir / rel}: attribute fps = {fps:g} is not a frame rate; OpenSceneFlow's "
                "timestamps need one (re-run 'mmflow prepare' with --fps)"
            )
        counted = functools.partial(counts.setdefault(part, PartitionCount()).add, sequence)
        total, flow = index.setdefault(part, ([], []))
        sf = ShardFile(job.ds.out_dir / rel)
        try:
            for run in scene_runs([int(k) for k in sf.ks], [bool(h) for h in sf.has_flow]):
                scene = f"{osf_scene_stem(sequence)}-k{run[0]}"
                t, fl = _osf_scene(job.out, part, scene, sf, run, fps, counted)
                total += t
                flow += fl
        finally:
            sf.close()
    for part, (total, flow) in index.items():
        atomic_write(job.out.path(part, "index_total.pkl"), pickle.dumps(total))
        atomic_write(job.out.path(part, "index_flow.pkl"), pickle.dumps(flow))
        atomic_write(job.out.path(part, "index_eval.pkl"), pickle.dumps(flow))
    return counts


# ----------------------------------------------------------------------------- milliFlow
#: Our coarse classes to milliFlow's five labels (the subject's own left and right).
MILLIFLOW_LABEL_OF = {
    "head": "body",
    "torso": "body",
    "left_arm": "l_arm",
    "right_arm": "r_arm",
    "left_leg": "l_leg",
    "right_leg": "r_leg",
    **{n: n for n in LABEL_NAMES},
}
#: A sample name that milliFlow's loader orders by the number it ends with (its sort key
#: is the text after the last '_' and then the last '-', up to the first '.', evaluated as
#: a Python literal: a number with a leading zero would not parse).
_MILLIFLOW_NAME = re.compile(r"(?:[A-Za-z0-9]*[_-])?(0|[1-9][0-9]*)")


def milliflow_label_table(attrs: ShardAttrs, path) -> np.ndarray:
    """(coarse classes,) the milliFlow label index (0-4 in LABEL_NAMES) of each of a
    shard's coarse classes (its ``label_names`` or ``coarse_names``)."""
    names = attrs.label_names or attrs.coarse_names
    try:
        return np.array([LABEL_NAMES.index(MILLIFLOW_LABEL_OF[n]) for n in names], np.uint8)
    except KeyError as exc:
        raise UserError(
            f"{path}: coarse class {exc.args[0]!r} has no milliFlow label ({', '.join(LABEL_NAMES)})"
        ) from None


def milliflow_labels(table: np.ndarray, coarse: np.ndarray, path) -> np.ndarray:
    """milliFlow labels of a frame's ``part_coarse`` through a shard's label table."""
    if len(coarse) and coarse.max() >= len(table):
        raise UserError(f"{path}: part_coarse {int(coarse.max())} is beyond its {len(table)} coarse_names")
    return table[np.asarray(coarse, np.int64)]


def milliflow_clips(sequence: str, attrs: ShardAttrs, sf: ShardFile) -> list[tuple[str, str, list[tuple[int, str]]]]:
    """(person, clip, [(K, sample name)]) of a shard: a milliFlow-imported shard keeps its
    person, clip and sample names; others become one person per sequence and one clip per
    run of consecutive frames, samples named ``frame_K``."""
    ks = [int(k) for k in sf.ks]
    if attrs.source_format == "milliflow":
        person, _, clip = sequence.partition("/")
        pairs = [k for k, h in zip(ks, sf.has_flow) if h]
        names = [sf.names[sf.row[k]] if sf.names else "" for k in pairs]
        keep = all(_MILLIFLOW_NAME.fullmatch(n) for n in names) and len(set(names)) == len(names)
        return [
            (
                person if clip else flat_id(sequence),
                clip or "clip",
                [(k, names[j] if keep else f"sample_{j}") for j, k in enumerate(pairs)],
            )
        ]
    return [
        (flat_id(sequence), f"k{run[0]}", [(k, f"frame_{k}") for k in run[:-1]])
        for run in scene_runs(ks, [bool(h) for h in sf.has_flow])
    ]


def write_milliflow(job: ExportJob) -> dict:
    counts: dict[str, PartitionCount] = {}
    for rel, sequence in tqdm(job.shard_files(), desc="export", unit="shard", disable=not job.progress):
        part, attrs = job.folder_of[sequence], job.attrs_of[rel]
        sf = ShardFile(job.ds.out_dir / rel)
        table = milliflow_label_table(attrs, sf.path)
        try:
            for person, clip, samples in milliflow_clips(sequence, attrs, sf):
                for k, name in samples:
                    a, b = sf.frame(k), sf.frame(k + 1, ("points", "power"))
                    valid = np.asarray(a["flow_valid"], bool)
                    label = milliflow_labels(table, a.get("part_coarse", np.zeros(len(valid), np.uint8)), sf.path)
                    p1 = np.asarray(a["points"], np.float64)
                    pc1 = np.column_stack([p1, a["power"], label, (~valid).astype(np.float64)])
                    pc2 = np.column_stack([b["points"], b["power"]])
                    sample_json(
                        job.out.path(part, person, clip, f"{name}.json"),
                        {"pc1": pc1, "pc2": pc2, "gt": p1 + np.asarray(a["flow"], np.float64)},
                        f"{sf.path} frame {k}",
                    )
                    counts.setdefault(part, PartitionCount()).add(sequence, len(valid), 0, a["flow"], valid)
        finally:
            sf.close()
    return counts


# ----------------------------------------------------------------------------- the run
WRITERS = {"diff-json": write_diff_json, "opensceneflow": write_opensceneflow, "milliflow": write_milliflow}


def export(out_dir: Path, dest: Path, cfg: ExportConfig, progress: bool = True) -> dict:
    """Export the shards of ``out_dir`` to ``dest`` as ``cfg.fmt`` (see the module), with
    its manifest; returns the manifest (its ``notes`` say what the target cannot hold)."""
    if cfg.fmt not in WRITERS:
        raise UserError(f"--format {cfg.fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")
    ds = ShardDataset(out_dir)
    if not ds.samples:
        raise UserError(f"{Path(out_dir) / 'index.json'}: lists no samples to export")
    attrs_of = {rel: read_attrs(ds.out_dir / rel) for rel in sorted({s["file"] for s in ds.samples})}
    folder_of, rule = plan_partitions(ds.samples, cfg)
    raw = {p for a in attrs_of.values() for p in raw_sources(a)}  # each sequence and its dataset
    shard_files = [ds.out_dir / rel for rel in attrs_of]  # each as it resolves: a shard linked from elsewhere counts
    inputs = [Path(out_dir), ds.out_dir / INDEX_FILE, *shard_files, *sorted(raw)]
    with OutputFolder(dest, source=inputs, command="mmflow export") as out:
        prepare_destination(out, cfg.overwrite)
        counts = WRITERS[cfg.fmt](ExportJob(ds, folder_of, attrs_of, out, cfg, progress))
        options = {**asdict(cfg), "partitions": dict(cfg.partitions)}
        manifest = build_manifest(out_dir, out.out_dir, cfg.fmt, options, attrs_of, counts, rule)
        atomic_write(out.path(MANIFEST_FILE), manifest)
        atomic_write(out.path("README.md"), render_readme(manifest))
    return manifest
