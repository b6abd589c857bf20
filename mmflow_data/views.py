"""Looking at one annotated pair: the per-part table, the three-view plot with flow
arrows, and the PLY cloud with its flow line set."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import skeleton as sk
from .annotate import SOLVERS, solve_part_transforms
from .errors import UserError
from .io import atomic_write
from .mmbody import MmBodyRoot, Sequence
from .prepare import PrepareConfig, annotate_raw_pair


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
            raise UserError(f"{path}: its raw source {src} is not on this machine")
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
    atomic_write(out_png, lambda tmp: fig.savefig(tmp, format="png", dpi=90))
    plt.close(fig)
    return out_png


def ply_bytes(points: np.ndarray, colours: np.ndarray | None = None, edges: np.ndarray | None = None) -> bytes:
    """A binary little-endian PLY: vertices (N, 3) as float32, optional colours (N, 3) in
    [0, 1] as uchar red/green/blue, optional edges (E, 2) as int vertex1/vertex2 (a line
    set, as open3d and MeshLab read it)."""
    n = len(points)
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
            "property float x", "property float y", "property float z"]
    fields = [("xyz", "<f4", (3,))]
    if colours is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
        fields.append(("rgb", "u1", (3,)))
    vert = np.zeros(n, dtype=fields)
    vert["xyz"] = points
    if colours is not None:
        vert["rgb"] = np.clip(np.round(np.asarray(colours) * 255), 0, 255)
    body = vert.tobytes()
    if edges is not None:
        head += [f"element edge {len(edges)}", "property int vertex1", "property int vertex2"]
        body += np.asarray(edges, "<i4").tobytes()
    return ("\n".join(head + ["end_header"]) + "\n").encode("ascii") + body


def write_ply(view: FrameView, out_ply: Path) -> tuple[Path, Path]:
    """Write the part-coloured cloud (out.ply) and the flow as a line set (out_flow.ply)."""
    p, f = view.record["points"], view.record["flow"]
    out_ply = Path(out_ply)
    atomic_write(out_ply, ply_bytes(p, _part_colours(view.record["part"])))
    n = len(p)
    flow_path = out_ply.with_name(out_ply.stem + "_flow.ply")
    atomic_write(flow_path, ply_bytes(np.concatenate([p, p + f]), edges=np.stack([np.arange(n), np.arange(n) + n], 1)))
    return out_ply, flow_path


def shard_label_table(path: Path, k: int) -> str:
    """Points and mean flow per label of frame K of a shard that has no raw source to
    re-annotate (milliFlow), with the source's own label names."""
    from .shards import ShardFile, read_attrs
    from .stats import label_names

    field, names = label_names(read_attrs(path))
    sf = ShardFile(path)
    try:
        fr = sf.frame(k)
    finally:
        sf.close()
    if "flow" not in fr:
        raise UserError(f"{path}: frame {k} has no flow (no pair starts there)")
    labels = fr.get(field, np.zeros(len(fr["points"]), np.uint8))
    mag = np.linalg.norm(fr["flow"], axis=1) * 1000
    lines = [f"{'label':10s} {'points':>6s} {'mean |flow| mm':>15s}", "-" * 33]
    for i, name in enumerate(names):
        sel = labels == i
        lines.append(f"{name:10s} {int(sel.sum()):6d} {mag[sel].mean() if sel.any() else float('nan'):15.2f}")
    return "\n".join(lines)
