"""The parallel, resumable raw -> shards run (``mmflow prepare``)."""

from __future__ import annotations

import ctypes
import json
import multiprocessing as mp
import os
import re
import signal
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import NamedTuple

import h5py  # noqa: F401  (imported once here, not in every forked worker)
import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from . import __version__
from . import skeleton as sk
from .annotate import (
    PAPER_ANNOTATION,
    AnnotateConfig,
    PartLayout,
    blend_flow,
    crop_and_label,
    flow_from_parts,
    joint_distance,
    joint_part,
    mesh_flow,
    solve_part_transforms,
    vertex_parts,
)
from .arbe import FRAME_RATE_HZ, VELOCITY_STEP_MPS
from .body_model import read_body_faces, read_skin_weights
from .confidence import gt_error_bound, label_margin
from .doppler import measured_prior, radial_prior
from .errors import UserError
from .files import OutputFolder, atomic_write, plan_outputs, read_bounded, real, safe_relative
from .mmbody import UNUSABLE_MESH, MmBodyError, MmBodyRoot, Sequence, read_npz
from .shards import ShardAttrs, mark_unfinished, redo_reason, write_index, write_sequence_shard
from .surface import cell_hits, surface_bound, surface_flow, surface_labels

PAPER_TRAIN = tuple(range(0, 6)) + tuple(range(7, 17))
PAPER_TEST = (6, 17, 18, 19)


@dataclass(frozen=True)
class PrepareConfig:
    """fps (C), doppler_scale (alpha) and doppler_sign (sigma) build the measured prior;
    split: 'all' (folder splits), 'paper' (train 0-5, 7-16 / test 6, 17-19 of train/) or a
    JSON file mapping sequence ids to splits; body_model: an SMPL-X file whose skinning
    weights assign vertices to parts."""

    annotate: AnnotateConfig = field(default_factory=AnnotateConfig)
    fps: float = FRAME_RATE_HZ
    doppler_scale: float = 1.0
    doppler_sign: float = 1.0
    split: str = "all"
    body_model: str | None = None

    def __post_init__(self):
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise UserError(f"--fps must be a positive frame rate, got {self.fps}")
        if not (np.isfinite(self.doppler_scale) and self.doppler_scale > 0):
            raise UserError(
                f"--doppler-scale must be a positive finite factor, got {self.doppler_scale} (0 would write an "
                "all-zero Doppler prior; the sign is --doppler-sign's)"
            )
        if self.doppler_sign not in (1.0, -1.0):
            raise UserError(f"--doppler-sign must be 1 or -1, got {self.doppler_sign}")


def config_from_dict(d: dict) -> PrepareConfig:
    """The PrepareConfig stored in a shard's ``config`` attribute (``asdict`` of one); a
    config stored before the flow and label rules existed held the paper's."""
    try:
        d = dict(d)
        annotate = {"flow": PAPER_ANNOTATION.flow, "labels": PAPER_ANNOTATION.labels, **d.pop("annotate", {})}
        return PrepareConfig(annotate=AnnotateConfig(**annotate), **d)
    except TypeError as exc:
        raise UserError(f"the stored prepare config is not one this version reads ({exc})") from None


def split_of(seq_id: str, split: str, mapping: dict | None = None) -> str | None:
    """The shard split of a sequence, or None when the split leaves it out."""
    if split == "all":
        return seq_id.split("/")[0]
    if split == "paper":
        m = re.fullmatch(r"train/sequence_(\d+)", seq_id)
        if not m:
            return None
        i = int(m.group(1))
        return "train" if i in PAPER_TRAIN else "test" if i in PAPER_TEST else None
    if mapping is None:
        raise UserError(f"split '{split}' needs a mapping")
    return mapping.get(seq_id)


#: The largest split file read (bytes): a JSON map of sequence ids to split names, about
#: 50 bytes a sequence, so 16 MiB is far beyond any dataset's.
MAX_SPLIT_FILE_BYTES = 16 << 20


def load_split_mapping(split: str) -> dict | None:
    """The {sequence id: split name} of a JSON split file (None for 'all' and 'paper');
    every split name must be a plain relative name (it becomes a folder)."""

    if split in ("all", "paper"):
        return None
    p = Path(split)
    try:
        mapping = json.loads(read_bounded(p, MAX_SPLIT_FILE_BYTES, "split file").decode("utf-8"))
    except FileNotFoundError:
        raise UserError(f"{p}: split file not found (use 'all', 'paper' or a JSON file)") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise UserError(f"{p}: split file is not valid JSON ({str(exc)[:80]})") from None
    if not isinstance(mapping, dict) or not all(isinstance(v, str) for v in mapping.values()):
        raise UserError(f"{p}: split file must map sequence ids to split names")
    for seq_id, name in mapping.items():
        try:
            safe_relative(name, "split name")
        except ValueError as exc:
            raise UserError(f"{p}: sequence '{seq_id}': {exc}") from None
    return mapping


def select_sequences(root: MmBodyRoot, cfg: PrepareConfig) -> list[tuple[Sequence, str]]:
    """(sequence, split) of every sequence the split keeps; a split file naming a
    sequence the root lacks, or keeping none, is an error naming them."""
    mapping = load_split_mapping(cfg.split)
    selected = [(seq, split) for seq in root if (split := split_of(seq.seq_id, cfg.split, mapping)) is not None]
    if mapping is not None:
        missing = sorted(set(mapping) - {seq.seq_id for seq in root})
        if missing:
            raise UserError(f"{cfg.split}: {len(missing)} sequence(s) not in {root.root}: {', '.join(missing[:5])}")
    if not selected:
        raise UserError(f"{root.root}: split '{cfg.split}' keeps no sequence")
    return selected


def reference_vertex_parts(seq: Sequence, skin_weights: np.ndarray | None = None) -> np.ndarray | None:
    """The part of every mesh vertex (V,), fixed for the whole sequence: a vertex of the
    rigged mesh belongs to the same part in every pose. By the largest skinning weight
    when given, else by the nearest bone at the sequence's first readable, finite mesh.
    None when the sequence has no such mesh (or, with skinning weights, no frame)."""
    if skin_weights is not None:
        return _parts_by_skin(seq, seq.frames[0], skin_weights) if seq.frames else None
    for k in seq.frames:
        try:
            mesh = seq.mesh(k)
        except MmBodyError:
            continue
        if mesh.is_usable:
            return vertex_parts(mesh.vertices, mesh.joints)
    return None


def _parts_by_skin(seq: Sequence, k: int, skin_weights: np.ndarray) -> np.ndarray:
    """Each vertex's part by its largest skinning weight, once the sequence's meshes are
    known to have as many vertices as the body model (read from frame ``k``'s mesh)."""
    try:
        n_vertices = len(seq.mesh(k).vertices)
    except MmBodyError:
        n_vertices = len(skin_weights)  # an unreadable mesh is counted when its pair is annotated
    if n_vertices != len(skin_weights):
        raise UserError(
            f"{seq.path}: meshes have {n_vertices} vertices, the body model's skinning weights "
            f"{len(skin_weights)}: pass the SMPL-X model these meshes were fitted with"
        )
    return joint_part()[np.argmax(skin_weights, axis=1)]


class BodySurface(NamedTuple):
    """What the surface rule casts rays at, fixed for a sequence: the body model's
    triangles (F, 3) and the part of every mesh vertex (V,)."""

    faces: np.ndarray
    vertex_part: np.ndarray


#: Where a raw root may carry the body model its meshes were made with, as a synthetic
#: root carries its procedural body's.
ROOT_BODY_MODEL_GLOB = "body_model/SMPLX_*.npz"


def with_root_body_model(cfg: PrepareConfig, raw_root: Path | str) -> PrepareConfig:
    """``cfg`` with the raw root's own body model (its one ``ROOT_BODY_MODEL_GLOB`` file)
    where a configured rule needs the triangles and no ``--body-model`` was given; else ``cfg``."""
    if cfg.body_model is not None or not cfg.annotate.needs_faces:
        return cfg
    found = sorted(Path(raw_root).glob(ROOT_BODY_MODEL_GLOB))
    return replace(cfg, body_model=str(found[0])) if len(found) == 1 else cfg


def require_body_model(cfg: PrepareConfig) -> None:
    """UserError, one line saying what to pass, where the configured rules need the body
    model's triangles and no ``--body-model`` is given."""
    if cfg.annotate.needs_faces and cfg.body_model is None:
        raise UserError(
            "the surface rule (--flow surface, --labels surface: the defaults) casts rays at the body "
            "model's triangles: pass --body-model SMPLX_*.npz (or keep it in the raw root's body_model/, "
            "as a synthetic root does), or --flow rigid --labels bone for the paper's protocol"
        )


def body_surface(cfg: PrepareConfig, vertex_part: np.ndarray | None) -> BodySurface | None:
    """The sequence's BodySurface where the configured rules need one (else None)."""
    if not cfg.annotate.needs_faces or vertex_part is None:
        return None
    require_body_model(cfg)
    # the vertex parts came from the model's own skinning weights (``reference_vertex_parts``),
    # which checked the meshes' vertex count against it, and the model's faces index its vertices
    return BodySurface(read_body_faces(cfg.body_model), vertex_part)


#: The pair key of which returns' cells saw a surface moving as their Doppler says (the
#: surface flow's; counted by ``prepare_sequence``, never written).
SURFACE_FOUND = "surface_found"
#: The record key of a frame's cell hits (``surface.cell_hits``): cast once for its labels,
#: read again by its pair's flow, then dropped; not a shard field, so it is never written.
CELL_HITS = "cell_hits"
#: The record key of each point's rival part (``confidence.label_margin``): the pair's
#: error bound reads it; it is not a shard field, so it is never written.
RIVAL_PART = "rival_part"


def annotate_frame(
    points: np.ndarray,
    velocity: np.ndarray,
    power: np.ndarray,
    mesh,
    cfg: PrepareConfig,
    finite_rows: np.ndarray | None = None,
    surface: BodySurface | None = None,
) -> dict:
    """Crop and label one frame; the per-frame datasets of the schema. ``finite_rows``:
    the rows without NaN or inf (``RadarFrame.finite_rows``); no other row is kept;
    ``surface``: the sequence's BodySurface, which the surface label rule needs."""
    if finite_rows is not None and len(finite_rows) < len(points):
        crop = crop_and_label(points[finite_rows], mesh, cfg.annotate)
        keep = finite_rows[crop.rows]
    else:
        crop = crop_and_label(points, mesh, cfg.annotate)
        keep = crop.rows
    p = points[keep]
    part, coarse, margin, rival = crop.part, crop.coarse, crop.margin_m, crop.rival_part
    hits = {}
    if cfg.annotate.labels == "surface":
        if surface is None:
            raise ValueError("the surface label rule needs the sequence's BodySurface")
        hits[CELL_HITS] = cell_hits(p, mesh.vertices, surface.faces)
        seen, found = surface_labels(p, hits[CELL_HITS], surface.faces, surface.vertex_part)
        part = np.where(found, seen, part).astype(np.uint8)  # a cell without a hit keeps its nearest bone
        coarse = sk.PART_COARSE[part]
        margin, rival = label_margin(p, mesh.joints, part)
    return {
        "points": p,
        "velocity": velocity[keep],
        "power": power[keep],
        "raw_index": keep,
        "part": part,
        "part_coarse": coarse,
        "prior_doppler": measured_prior(p, velocity[keep], cfg.fps, cfg.doppler_scale, cfg.doppler_sign),
        "label_margin_m": margin,
        RIVAL_PART: rival,
        "empty": len(keep) == 0,
        **hits,
    }


def annotate_pair_fields(
    rec: dict,
    mesh_a,
    mesh_b,
    cfg: PrepareConfig,
    vertex_part: np.ndarray | PartLayout,
    truth: dict | None = None,
    surface: BodySurface | None = None,
) -> dict:
    """Per-part transforms, flow and priors of the pair (K, K+1) for frame K's record;
    ``vertex_part`` (V,) from ``reference_vertex_parts``, or their ``PartLayout``;
    ``surface``: the sequence's BodySurface, which the surface flow rule needs."""
    a = cfg.annotate
    pt = solve_part_transforms(mesh_a, mesh_b, a.solver, vertex_part, a.min_part_vertices)
    seen, labels = None, {}
    if a.needs_faces:
        if surface is None:
            raise ValueError("the surface rules need the sequence's BodySurface")
        seen = surface_pair_flow(rec, mesh_a, mesh_b, cfg, surface)
    if a.labels == "surface":  # the frame's label refined by its Doppler against the motion to K+1
        part = np.where(seen.found, seen.part, rec["part"]).astype(np.uint8)
        labels = dict(zip(("part", "part_coarse"), (part, sk.PART_COARSE[part])))
        labels["label_margin_m"], labels[RIVAL_PART] = label_margin(rec["points"], mesh_a.joints, part)
    part, margin, rival = (labels.get(k, rec[k]) for k in ("part", "label_margin_m", RIVAL_PART))
    flow, ok = flow_from_parts(rec["points"], part, pt.transforms, pt.valid)
    bound = None
    if a.flow in ("rigid", "surface"):  # the rigid rule's bound (mmflow_data.confidence)
        bound = gt_error_bound(rec["points"], part, pt.transforms, pt.valid, pt.max_residual_mm / 1000.0, margin, rival)
    non_rigid = (
        mesh_flow(rec["points"], mesh_a.vertices, mesh_b.vertices, a.mesh_flow_k)
        if a.mesh_flow or a.flow in ("mesh", "blend")
        else None
    )
    if a.flow == "surface":
        labels[SURFACE_FOUND] = seen.found
        flow = np.where(seen.found[:, None], seen.flow, flow)  # a cell without a hit keeps the rigid rule
        ok = ok | seen.found
        bound = np.where(seen.found, surface_bound(seen.spread_m), bound)
    elif a.flow == "mesh":
        flow, ok = non_rigid, np.ones(len(non_rigid), bool)
    elif a.flow == "blend":
        mixed = blend_flow(flow, non_rigid, joint_distance(rec["points"], mesh_a.joints))
        flow = np.where(ok[:, None], mixed, non_rigid)  # where the part is invalid, the mesh motion alone
        ok = np.ones(len(flow), bool)
    out = {
        "flow": flow,
        "flow_valid": ok,
        "prior_radial": radial_prior(flow, rec["points"]),
        "part_transforms": pt.transforms,
        "part_valid": pt.valid,
        "part_residual_mm": pt.residual_mm,
        **labels,
    }
    if bound is not None:
        out["gt_error_bound_m"] = bound
    if a.mesh_flow:
        out["flow_mesh"] = non_rigid
    if truth is not None:
        out["flow_true"] = truth["displacement"][rec["raw_index"]]
    return out


def surface_pair_flow(rec: dict, mesh_a, mesh_b, cfg: PrepareConfig, surface: BodySurface):
    """``surface.surface_flow`` of frame K's returns (its record's cell hits, cast again
    where the record has none), with their measured radial motion (the measured prior's
    length) and the radar's velocity bin as a displacement per frame."""
    hits = rec.get(CELL_HITS)
    hits = cell_hits(rec["points"], mesh_a.vertices, surface.faces) if hits is None else hits
    measured = (cfg.doppler_scale * cfg.doppler_sign / cfg.fps) * np.asarray(rec["velocity"], np.float64)
    bin_m = VELOCITY_STEP_MPS * cfg.doppler_scale / cfg.fps
    return surface_flow(
        rec["points"], hits, measured, mesh_a.vertices, mesh_b.vertices, surface.faces, surface.vertex_part, bin_m
    )


def read_truth(seq: Sequence, k: int, rows=None) -> dict | None:
    """The synthetic truth sidecar of frame K (true displacement (N, 3) of every raw
    return), or None where there is none; MmBodyError naming the file when it is broken
    or shorter than the raw ``rows`` it must cover."""
    tp = seq.truth_path(k)
    if not tp.is_file():
        return None
    truth = read_npz(tp, ["displacement"])
    d = truth["displacement"]
    if d.ndim != 2 or d.shape[1] != 3:
        raise MmBodyError(tp, f"displacement has shape {d.shape}, expected (N, 3)")
    if rows is not None and len(rows) and int(np.max(rows)) >= len(d):
        raise MmBodyError(
            tp, f"displacement has {len(d)} rows, but the radar frame has at least {int(np.max(rows)) + 1}"
        )
    return truth


#: Fields stored as float32 that must be finite there (part_transforms is float64 and NaN
#: where a part is invalid, by design).
FLOAT32_FIELDS = (
    "points",
    "prior_doppler",
    "flow",
    "prior_radial",
    "flow_mesh",
    "flow_true",
    "label_margin_m",
    "gt_error_bound_m",
)


def nonfinite_field(rec: dict) -> str | None:
    """The first FLOAT32_FIELDS field of ``rec`` that holds a value that is not finite
    once cast to float32 (the stored type), or None."""
    for name in FLOAT32_FIELDS:
        if name in rec:
            with np.errstate(over="ignore", invalid="ignore"):
                if not np.isfinite(np.asarray(rec[name]).astype(np.float32)).all():
                    return name
    return None


def annotate_raw_pair(seq: Sequence, k: int, cfg: PrepareConfig, vertex_part: np.ndarray | None = None):
    """Annotate the raw pair (K, K+1) in memory, exactly as ``mmflow prepare`` does: the
    frame-K record with its pair fields (and ``flow_true`` where the synthetic truth
    exists), both meshes and the sequence's vertex parts (``reference_vertex_parts``,
    computed here unless given: pass them when annotating many pairs of one sequence)."""
    ma, mb, ra = seq.mesh(k), seq.mesh(k + 1), seq.radar(k)
    cfg = with_root_body_model(cfg, seq.path.parents[len(Path(seq.seq_id).parts) - 1])
    vpart = reference_vertex_parts(seq, read_skin_weights(cfg.body_model)) if vertex_part is None else vertex_part
    if not (ma.is_usable and mb.is_usable):
        raise MmBodyError(
            seq.mesh_path(k if not ma.is_usable else k + 1),
            f"{UNUSABLE_MESH}; this pair has no ground truth (mmflow validate lists such frames)",
        )
    surface = body_surface(cfg, vpart)
    rec = annotate_frame(ra.xyz, ra.velocity, ra.power, ma, cfg, ra.finite_rows, surface)
    truth = read_truth(seq, k, rec["raw_index"])
    rec.update(annotate_pair_fields(rec, ma, mb, cfg, vpart, truth, surface))
    rec.pop(CELL_HITS, None)
    rec.pop(SURFACE_FOUND, None)
    return rec, ma, mb, vpart


def shard_attrs(seq: Sequence, split: str, cfg: PrepareConfig) -> ShardAttrs:
    """The file attributes of a prepared sequence's shard, apart from its skip counts."""
    a = cfg.annotate
    return ShardAttrs(
        **{
            "source_path": str(seq.path),
            "sequence": seq.seq_id,
            "split": split,
            "radius_m": a.radius_m,
            "crop_to": a.crop_to,
            "fps": cfg.fps,
            "doppler_scale": cfg.doppler_scale,
            "doppler_sign": cfg.doppler_sign,
            "solver": a.solver,
            "flow_rule": a.flow,
            "label_rule": a.labels,
            "part_names": list(sk.PART_NAMES),
            "coarse_names": list(sk.COARSE_NAMES),
            "skeleton_parents": sk.PARENTS,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "package_version": __version__,
            "prior_radial_source": "ground-truth flow (training prior)",
            "prior_doppler_source": "measured Doppler velocity",
            "config": asdict(cfg),
            "has_doppler": True,
            "source_format": "mmbody",
        }
    )


@dataclass
class SkipLog:
    """What ``prepare_sequence`` left out, keyed by frame K (as text, as the shard stores
    it): frames skipped and why, radar rows dropped as non-finite, pairs skipped and why,
    and pairs whose synthetic truth could not be read."""

    skipped: dict[str, str] = field(default_factory=dict)
    filtered: dict[str, int] = field(default_factory=dict)
    skipped_pairs: dict[str, str] = field(default_factory=dict)
    truth_unreadable: dict[str, str] = field(default_factory=dict)
    surface_seen: list[int] = field(default_factory=lambda: [0, 0])  # returns whose cell saw a surface, of all

    def surface_share(self) -> float | None:
        """The share of the surface flow's returns whose cell saw a surface moving as their
        Doppler says (None without the surface flow)."""
        seen, total = self.surface_seen
        return seen / total if total else None


#: Below this share of returns whose cell saw a surface moving as their Doppler says, the
#: Doppler's sign or frame rate is likely wrong: on a synthetic dev root, 99.3 % with the
#: right sign and 74.2 % with the wrong one.
SURFACE_SHARE_WARN = 0.9


def _annotate_pair(seq: Sequence, records: dict, meshes: tuple, prev: int, how: tuple, log: SkipLog) -> None:
    """Add pair (prev, prev + 1)'s fields to ``records[prev]`` from the frames' ``meshes``
    (``how``: the PrepareConfig, the vertices' ``PartLayout`` and the ``BodySurface``), or log why the
    pair is skipped, and count the returns whose cell saw a surface moving as their Doppler says."""
    cfg, vpart, surface = how
    try:
        truth = read_truth(seq, prev, records[prev]["raw_index"])
    except MmBodyError as exc:  # the pair stands without its synthetic truth
        truth, log.truth_unreadable[str(prev)] = None, str(exc)
    pair = annotate_pair_fields(records[prev], meshes[0], meshes[1], cfg, vpart, truth, surface)
    records[prev].pop(CELL_HITS, None)  # read by its pair alone
    found = pair.pop(SURFACE_FOUND, None)
    if found is not None:
        log.surface_seen[0] += int(found.sum())
        log.surface_seen[1] += len(found)
    bad = nonfinite_field(pair)
    if bad:
        log.skipped_pairs[str(prev)] = f"'{bad}' of pair ({prev}, {prev + 1}) is not finite in float32"
    else:
        records[prev].update(pair)


def prepare_sequence(seq: Sequence, split: str, out_path: Path, cfg: PrepareConfig) -> dict:
    """Annotate every frame and pair of one sequence and write its shard atomically.
    Bad frames are skipped and counted with their reason."""
    t0 = time.perf_counter()
    vpart = reference_vertex_parts(seq, read_skin_weights(cfg.body_model))
    layout = None if vpart is None else PartLayout.of(vpart)  # grouped once for all pairs
    surface = body_surface(cfg, vpart)
    records: dict[int, dict] = {}
    meshes: dict[int, object] = {}
    log = SkipLog()
    for k, link in seq.outside_links.items():  # never read: counted with the frames skipped
        log.skipped[str(k)] = f"{link}: a symbolic link out of the sequence folder"
    for k in seq.frames:
        try:
            mesh = seq.mesh(k)
            if not mesh.is_usable:
                log.skipped[str(k)] = UNUSABLE_MESH
                continue
            radar = seq.radar(k)
        except MmBodyError as exc:
            log.skipped[str(k)] = str(exc)
            continue
        records[k] = annotate_frame(radar.xyz, radar.velocity, radar.power, mesh, cfg, radar.finite_rows, surface)
        bad = nonfinite_field(records[k])
        if bad:
            log.skipped[str(k)] = f"'{bad}' is not finite in float32 (the mesh is far out of range)"
            records.pop(k)
            continue
        if radar.nonfinite_count:
            log.filtered[str(k)] = radar.nonfinite_count
        meshes[k] = mesh
        if k - 1 in records:
            _annotate_pair(seq, records, (meshes[k - 1], mesh), k - 1, (cfg, layout, surface), log)
            meshes.pop(k - 1, None)
        meshes.pop(k - 2, None)
        records.get(k - 1, {}).pop(CELL_HITS, None)  # a frame whose pair was not made keeps none either
    for rec in records.values():
        rec.pop(CELL_HITS, None)
    attrs = replace(
        shard_attrs(seq, split, cfg),
        skipped_frames=log.skipped,
        truth_unreadable=log.truth_unreadable,
        skipped_pairs=log.skipped_pairs,
        nonfinite_rows_dropped=log.filtered,
    )
    pairs = [k for k, r in records.items() if "flow" in r]
    summary = {
        "sequence": seq.seq_id,
        "split": split,
        "frames": len(seq.frames),
        "pairs": len(pairs),
        "skipped": log.skipped,
        "skipped_pairs": log.skipped_pairs,
        "nonfinite_rows_dropped": sum(log.filtered.values()),
        "empty": sum(1 for r in records.values() if r["empty"]),
        "seconds": 0.0,
        "surface_share": log.surface_share(),
    }
    if not records:  # nothing readable: no shard (a rerun tries again), the summary says why
        summary.update(points={"min": 0, "median": 0.0, "max": 0}, no_shard="no readable frame")
        return summary
    write_sequence_shard(out_path, records, attrs)
    pts = np.array([len(records[k]["points"]) for k in pairs]) if pairs else np.zeros(1, int)
    summary.update(
        points={"min": int(pts.min()), "median": float(np.median(pts)), "max": int(pts.max())},
        seconds=time.perf_counter() - t0,
    )
    return summary


#: Linux's prctl option that signals a process when its parent dies.
PR_SET_PDEATHSIG = 1


def _worker_init(parent_pid: int) -> None:
    """A pool worker that leaves quietly: it ends when its parent dies (SIGTERM from the
    kernel, on Linux) instead of writing tracebacks into a closed pipe, ends on SIGTERM
    without a traceback, and leaves Ctrl-C to the parent (which stops the pool)."""

    signal.signal(signal.SIGTERM, lambda *_: os._exit(1))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the parent check below still covers a dead parent
        pass
    if os.getppid() != parent_pid:
        os._exit(1)


def _worker(job):
    """One sequence with single-threaded BLAS: the small matrix products of the annotation
    gain nothing from threads, and with several workers the threads would fight for cores."""

    seq, split, out_path, cfg = job
    with threadpool_limits(limits=1):
        return prepare_sequence(seq, split, out_path, cfg)


#: What prepare does with a frame named twice (``frame_1`` and ``frame_01``): refuse the
#: run naming both files, or read the unpadded name (the user's pick).
DUPLICATE_FRAME_RULES = ("refuse", "unpadded")


def refuse_duplicate_frames(selected, rule: str) -> None:
    """UserError naming the first frame that is named twice, unless ``rule`` picks one."""
    if rule not in DUPLICATE_FRAME_RULES:
        raise UserError(f"--duplicate-frames {rule!r}: expected one of {', '.join(DUPLICATE_FRAME_RULES)}")
    if rule == "unpadded":
        return
    for seq, _ in selected:
        for k, names in seq.duplicate_frames.items():
            raise UserError(
                f"{seq.path}: frame {k} is named more than once ({', '.join(names)}); remove or rename "
                "one, or pass --duplicate-frames unpadded to read the unpadded name"
            )


def prepare(
    raw_root: Path | str,
    out_dir: Path | str,
    cfg: PrepareConfig,
    workers: int = 1,
    progress: bool = True,
    duplicate_frames: str = "refuse",
) -> dict:
    """Prepare shards for every sequence of ``raw_root`` (resumable: complete shards are
    kept, partial ones redone), then rebuild the index. A sequence that now yields no
    shard has its old shard removed from the folder and the index. Returns a summary."""

    raw_root = real(raw_root)
    root = MmBodyRoot(raw_root)
    cfg = with_root_body_model(cfg, raw_root)
    read_skin_weights(cfg.body_model)  # a file that is not an SMPL-X model fails here, before any work
    require_body_model(cfg)
    inputs = [raw_root, *(seq.path for seq in root)]  # a sequence linked from elsewhere is an input too
    inputs += [Path(cfg.body_model)] if cfg.body_model else []
    with OutputFolder(out_dir, source=inputs, command="mmflow prepare") as out:
        selected = select_sequences(root, cfg)
        refuse_duplicate_frames(selected, duplicate_frames)
        config = asdict(cfg)
        expect = {out.path(split, f"{seq.seq_id}.h5"): (split, seq.seq_id) for seq, split in selected}
        todo, done = plan_outputs(
            out,
            selected,
            lambda item: (item[1], f"{item[0].seq_id}.h5"),
            lambda path: redo_reason(path, config, expect[path]),
        )
        jobs = [(seq, split, path, cfg) for (seq, split), path, _ in todo]
        jobs.sort(key=lambda job: -len(job[0].frames))  # longest first: the workers finish together
        t0 = time.perf_counter()
        paths = [path for _, path, _ in todo] + [path for _, path in done]
        mark_unfinished(out.out_dir, "mmflow prepare")
        try:
            summaries = _run_jobs(jobs, workers, progress)
        except WorkerFailed as failed:  # the folder stays marked unfinished: no reader trusts it
            if isinstance(failed.cause, UserError):
                raise failed.cause from None
            raise UserError(
                f"mmflow prepare: a worker failed ({failed}); {len(failed.summaries)} of {len(jobs)} sequences "
                f"were prepared in {out.out_dir}; a rerun resumes"
            ) from None
        seconds = time.perf_counter() - t0
        dropped = drop_stale_shards(summaries, {seq.seq_id: path for (seq, _), path, _ in todo})
        index = write_index(out.out_dir, [p for p in paths if p.exists()])
        pairs = sum(s["pairs"] for s in summaries)
        summary = {
            "raw_root": str(raw_root),
            "out_dir": str(out.out_dir),
            "sequences": sorted(summaries, key=lambda s: s["sequence"]),
            "resumed": [seq.seq_id for (seq, _), _ in done],
            "pairs_written": pairs,
            "seconds": seconds,
            "redone": {seq.seq_id: why for (seq, _), _, why in todo if why != "missing"},
            "pairs_per_second": pairs / seconds if seconds > 0 else 0.0,
            "splits": index["splits"],
            "dropped_from_index": dropped,
        }
        atomic_write(out.path("prepare_summary.json"), summary)
    return summary


def drop_stale_shards(summaries: list[dict], path_of: dict[str, Path]) -> list[str]:
    """Remove the earlier shard of every sequence that this run found to yield none (its
    options now leave it no readable frame), so that the index no longer lists it; the
    sequence ids removed."""
    dropped = []
    for s in summaries:
        path = path_of.get(s["sequence"])
        if s.get("no_shard") and path is not None and path.exists():
            path.unlink()
            dropped.append(s["sequence"])
    return dropped


def _run_jobs(jobs: list, workers: int, progress: bool) -> list[dict]:
    """``_worker`` over the jobs, in a process pool when ``workers`` > 1, with one bar.

    A worker that fails (an exception, or a process that dies) stops the run with
    ``WorkerFailed``, which carries the summaries of the sequences done so far, so that the
    caller can still index the complete shards."""

    summaries: list[dict] = []
    with tqdm(total=len(jobs), desc="prepare", unit="seq", disable=not progress) as bar:
        if workers > 1 and len(jobs) > 1:
            _pooled(jobs, workers, summaries, bar)
        else:
            for job in jobs:
                summaries.append(_worker(job))
                bar.update(1)
    return summaries


class WorkerFailed(Exception):
    """A prepare worker raised or died; ``summaries`` holds the sequences that finished."""

    def __init__(self, cause: BaseException, summaries: list[dict]):
        super().__init__(f"{type(cause).__name__}: {cause}")
        self.cause, self.summaries = cause, summaries


def _pooled(jobs: list, workers: int, summaries: list[dict], bar) -> None:
    """Run the jobs on ``workers`` processes, appending each summary as it finishes.

    Every worker is forked once, by this (the main) thread, and lives for the whole run:
    no per-worker task limit, so no worker is ever replaced. A replacement would be forked
    by the pool's own thread, and Linux's parent-death signal (``_worker_init``) fires when
    that *thread* ends: ``multiprocessing.Pool(maxtasksperchild=4)`` lost replacement
    workers that way while they held its task queue's lock, and hung in ``terminate``
    after the last sequence in most runs of 40 or more sequences. The limit bought no
    memory: a worker's peak resident size is 91 MiB for the whole run against 88-92 MiB
    for workers retired after 4 sequences (56 synthetic sequences of 33 frames).
    ``concurrent.futures`` also reports a worker that dies (``BrokenProcessPool``) instead
    of waiting for its task forever."""

    context = mp.get_context("spawn" if os.name == "nt" else "fork")
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init, initargs=(os.getpid(),))
    try:
        for future in as_completed([pool.submit(_worker, job) for job in jobs]):
            summaries.append(future.result())
            bar.update(1)
    except BaseException as err:  # Ctrl-C included: no queued sequence starts, the running ones end now
        pool.shutdown(wait=False, cancel_futures=True)
        for child in mp.active_children():
            child.terminate()
        if isinstance(err, Exception):
            raise WorkerFailed(err, summaries) from err
        raise
    pool.shutdown(wait=True)
