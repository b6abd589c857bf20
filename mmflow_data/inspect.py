"""Inspection of frames and per-part transforms: tables, plots, PLY export, statistics,
ground-truth fidelity (synthetic truth), the Doppler check and the DiFF-JSON export."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import skeleton as sk
from .annotate import SOLVERS, solve_part_transforms
from .doppler import DopplerFit, fit_doppler, radial_directions
from .mmbody import MmBodyRoot, Sequence
from .prepare import PrepareConfig, annotate_raw_pair, read_skin_weights, reference_vertex_parts


@dataclass
class FrameView:
    """One annotated pair: PC1 record (with flow) and both solvers' transforms."""

    sequence: str
    k: int
    record: dict
    joints: np.ndarray
    transforms: dict  # solver -> PartTransforms


def _angle_axis(T: np.ndarray) -> tuple[float, np.ndarray]:
    aa = sk.rotation_to_axis_angle(T[:3, :3])
    ang = float(np.linalg.norm(aa))
    return np.degrees(ang), aa / ang if ang > 1e-12 else np.zeros(3)


def view_raw_pair(seq: Sequence, k: int, cfg: PrepareConfig = PrepareConfig()) -> FrameView:
    """Annotate pair (k, k+1) of a raw sequence with the configured solver, and solve both."""
    rec, ma, mb, vpart = annotate_raw_pair(seq, k, cfg)
    both = {s: solve_part_transforms(ma, mb, s, vpart, cfg.annotate.min_part_vertices) for s in SOLVERS}
    return FrameView(seq.seq_id, k, rec, ma.joints, both)


def resolve_sequence(path: Path, sequence: str | None) -> Sequence:
    """A raw sequence from a root (+ --sequence), a sequence folder, or a shard's source."""
    path = Path(path)
    if path.suffix == ".h5":
        from .shards import read_attrs

        a = read_attrs(path)
        src = Path(a["source_path"])
        if not src.is_dir():
            raise FileNotFoundError(f"{path}: its raw source {src} is not on this machine")
        return Sequence(a["sequence"], src)
    if (path / "radar").is_dir():
        return Sequence(path.name, path)
    root = MmBodyRoot(path)
    return root.sequence(sequence) if sequence else root.sequences[0]


def part_table(view: FrameView, solver: str = "kinematic") -> list[dict]:
    """Rows per part: points, rotation angle/axis, translation (mm), residual (mm), and the
    difference to the other solver (rotation deg, translation mm)."""
    other = [s for s in SOLVERS if s != solver][0]
    A, B = view.transforms[solver], view.transforms[other]
    counts = np.bincount(view.record["part"], minlength=sk.NUM_PARTS)
    rows = []
    for p, name in enumerate(sk.PART_NAMES):
        row = {"part": name, "points": int(counts[p]), "valid": bool(A.valid[p])}
        if A.valid[p]:
            ang, axis = _angle_axis(A.transforms[p])
            row.update(angle_deg=ang, axis=axis.round(3).tolist(),
                       translation_mm=float(np.linalg.norm(A.transforms[p][:3, 3]) * 1000),
                       residual_mm=float(A.residual_mm[p]))
        if A.valid[p] and B.valid[p]:
            dR = A.transforms[p][:3, :3] @ B.transforms[p][:3, :3].T
            row["diff_rot_deg"] = float(np.degrees(np.linalg.norm(sk.rotation_to_axis_angle(dR))))
            row["diff_trans_mm"] = float(np.linalg.norm(A.transforms[p][:3, 3] - B.transforms[p][:3, 3]) * 1000)
        rows.append(row)
    return rows


def format_part_table(rows: list[dict], solver: str) -> str:
    other = [s for s in SOLVERS if s != solver][0]
    head = (f"{'part':16s} {'pts':>4s} {'angle°':>7s} {'axis':>22s} {'trans mm':>9s} {'resid mm':>9s} "
            f"{'Δrot° vs ' + other:>15s} {'Δtrans mm':>9s}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if not r["valid"]:
            lines.append(f"{r['part']:16s} {r['points']:4d}  invalid (too few vertices or degenerate fit)")
            continue
        lines.append(f"{r['part']:16s} {r['points']:4d} {r['angle_deg']:7.2f} {str(r['axis']):>22s} "
                     f"{r['translation_mm']:9.1f} {r['residual_mm']:9.2f} {r.get('diff_rot_deg', float('nan')):15.3f} "
                     f"{r.get('diff_trans_mm', float('nan')):9.2f}")
    return "\n".join(lines)


def _part_colours(part: np.ndarray) -> np.ndarray:
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    return np.asarray([cmap(int(p) % 20)[:3] for p in part])


def plot_frame(view: FrameView, out_png: Path, flow_key: str = "flow", title: str | None = None) -> Path:
    """Three orthographic views (PC1 by part, flow arrows, skeleton) and a histogram of
    flow magnitude, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p, f = view.record["points"], view.record[flow_key]
    col = _part_colours(view.record["part"])
    J = view.joints
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.8))
    for ax, (i, j, name) in zip(axes[:3], ((0, 2, "front (X-Z)"), (0, 1, "top (X-Y)"), (1, 2, "side (Y-Z)"))):
        ax.scatter(p[:, i], p[:, j], c=col, s=6)
        ax.quiver(p[:, i], p[:, j], f[:, i], f[:, j], angles="xy", scale_units="xy", scale=0.2,
                  width=0.002, color="k", alpha=0.6)
        for a, b in sk.BONES[sk.BODY_BONE_MASK]:
            ax.plot(J[[a, b], i], J[[a, b], j], "-", color="0.3", lw=1)
        ax.set_aspect("equal")
        ax.set_title(f"{name}  (arrows ×5)")
        ax.set_xlabel("XYZ"[i] + " (m)")
        ax.set_ylabel("XYZ"[j] + " (m)")
    mag = np.linalg.norm(f, axis=1) * 1000
    axes[3].hist(mag, bins=30, color="tab:blue")
    axes[3].set_xlabel("flow magnitude (mm per frame)")
    axes[3].set_ylabel("points")
    fig.suptitle(title or f"{view.sequence} frame {view.k}: {len(p)} points")
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png


def write_ply(view: FrameView, out_ply: Path) -> tuple[Path, Path]:
    """Write the part-coloured cloud (out.ply) and the flow as a line set (out_flow.ply)."""
    import open3d as o3d

    p, f = view.record["points"], view.record["flow"]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.colors = o3d.utility.Vector3dVector(_part_colours(view.record["part"]))
    out_ply = Path(out_ply)
    o3d.io.write_point_cloud(str(out_ply), pc)
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.concatenate([p, p + f])),
                              o3d.utility.Vector2iVector(np.stack([np.arange(len(p)), np.arange(len(p)) + len(p)], 1)))
    flow_path = out_ply.with_name(out_ply.stem + "_flow.ply")
    o3d.io.write_line_set(str(flow_path), ls)
    return out_ply, flow_path


def _summary(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {"n": 0}
    return {"n": int(len(x)), "min": float(np.min(x)), "mean": float(np.mean(x)), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95)), "max": float(np.max(x))}


def shard_stats(out_dir: Path) -> dict:
    """Samples per split, points per sample, flow magnitude (mm), counts per part, and,
    where the synthetic truth is stored, the ground truth's own error per part (mm)."""
    from .shards import ShardDataset

    ds = ShardDataset(out_dir)
    splits: dict[str, int] = {}
    npts, mags, errs, err_part = [], [], [], []
    parts = np.zeros(sk.NUM_PARTS, np.int64)
    for i in range(len(ds)):
        s = ds[i]
        splits[ds.samples[i]["split"]] = splits.get(ds.samples[i]["split"], 0) + 1
        npts.append(len(s["pc1"]))
        mags.append(np.linalg.norm(s["flow"][s["flow_valid"]], axis=1) * 1000)
        if "part" in s:
            parts += np.bincount(s["part"], minlength=sk.NUM_PARTS)[:sk.NUM_PARTS]
        if "flow_true" in s:
            e = np.linalg.norm(s["flow"] - s["flow_true"], axis=1) * 1000
            errs.append(e[s["flow_valid"]])
            err_part.append(s["part"][s["flow_valid"]])
    out = {"samples": splits, "points_per_sample": _summary(np.array(npts)),
           "flow_magnitude_mm": _summary(np.concatenate(mags) if mags else np.zeros(0)),
           "points_per_part": dict(zip(sk.PART_NAMES, parts.tolist()))}
    if errs:
        e, ep = np.concatenate(errs), np.concatenate(err_part)
        solver = ds.attrs().get("solver", "?")
        out["groundtruth_error_mm"] = {solver: {"all": _summary(e), **{
            sk.PART_NAMES[p]: _summary(e[ep == p]) for p in range(sk.NUM_PARTS) if np.any(ep == p)}}}
    return out


class _SequenceParts:
    """``parts(seq)``: the sequence's vertex parts, computed once per sequence."""

    def __init__(self, cfg: PrepareConfig):
        self.skin = read_skin_weights(cfg.body_model)
        self.done: dict[str, np.ndarray | None] = {}

    def __call__(self, seq: Sequence):
        if seq.seq_id not in self.done:
            self.done[seq.seq_id] = reference_vertex_parts(seq, self.skin)
        return self.done[seq.seq_id]


def groundtruth_fidelity(raw_root: Path, cfg: PrepareConfig = PrepareConfig(), max_pairs: int = 200,
                         solvers=SOLVERS) -> dict:
    """Error |s_i - true displacement| (mm) of each solver's ground truth on synthetic data
    with a truth sidecar, overall and per part, over up to ``max_pairs`` pairs."""
    from dataclasses import replace

    root = MmBodyRoot(raw_root)
    pairs = [(s, k) for s in root for k, _ in s.pairs() if s.truth_path(k).is_file()]
    if not pairs:
        raise ValueError(f"{raw_root}: no truth sidecar (truth/frame_K.npz); fidelity needs synthetic data")
    step = max(1, len(pairs) // max_pairs)
    pairs = pairs[::step][:max_pairs]
    parts = _SequenceParts(cfg)
    out = {}
    for solver in solvers:
        c = replace(cfg, annotate=replace(cfg.annotate, solver=solver))
        e_all, p_all = [], []
        for seq, k in pairs:
            rec, *_ = annotate_raw_pair(seq, k, c, parts(seq))
            ok = rec["flow_valid"]
            e_all.append(np.linalg.norm(rec["flow"] - rec["flow_true"], axis=1)[ok] * 1000)
            p_all.append(rec["part"][ok])
        e, ep = np.concatenate(e_all), np.concatenate(p_all)
        out[solver] = {"all": _summary(e), **{sk.PART_NAMES[p]: _summary(e[ep == p])
                                              for p in range(sk.NUM_PARTS) if np.any(ep == p)}}
    return {"pairs": len(pairs), "solvers": out}


def doppler_check(path: Path, cfg: PrepareConfig = PrepareConfig(), max_pairs: int = 200) -> DopplerFit:
    """Fit measured velocity against ground-truth radial displacement over body points of
    a raw root or a shard folder."""
    path = Path(path)
    vs, gs = [], []
    if (path / "index.json").is_file():
        from .shards import ShardDataset

        ds = ShardDataset(path)
        step = max(1, len(ds) // max_pairs)
        for i in range(0, len(ds), step):
            s = ds[i]
            ok = s["flow_valid"]
            vs.append(s["feat1"][ok, 0])
            gs.append(np.einsum("nc,nc->n", s["flow"][ok], radial_directions(s["pc1"][ok])))
    else:
        root = MmBodyRoot(path)
        pairs = [(s, k) for s in root for k, _ in s.pairs()]
        step = max(1, len(pairs) // max_pairs)
        parts = _SequenceParts(cfg)
        for seq, k in pairs[::step][:max_pairs]:
            rec, *_ = annotate_raw_pair(seq, k, cfg, parts(seq))
            ok = rec["flow_valid"]
            vs.append(rec["velocity"][ok])
            gs.append(np.einsum("nc,nc->n", rec["flow"][ok], radial_directions(rec["points"][ok])))
    return fit_doppler(np.concatenate(vs), np.concatenate(gs), cfg.fps, cfg.doppler_sign)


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
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(json.dumps({"pc1": np.asarray(g1).tolist(), "pc2": np.asarray(pc2).tolist(),
                                   "gt_flow": s["flow"].astype(float).tolist()}))
        tmp.replace(target)
        n += 1
    return n
