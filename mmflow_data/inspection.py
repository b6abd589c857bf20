"""Looking at one annotated pair: the per-part table, the three-view plot with flow
arrows, and the PLY cloud with its flow line set."""

from __future__ import annotations

import io
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import skeleton as sk
from .annotate import SOLVERS, solve_part_transforms
from .arbe import FRAME_RATE_HZ
from .errors import UserError
from .files import atomic_write
from .mmbody import MmBodyError, MmBodyRoot, Sequence
from .plotting import pyplot
from .prepare import PrepareConfig, annotate_raw_pair
from .rigid import displacement_at, rotation_angle_axis
from .shards import ShardFile, read_attrs
from .stats import label_names


@dataclass
class FrameView:
    """One annotated pair: PC1 record (with flow) and both solvers' transforms."""

    sequence: str
    k: int
    record: dict
    joints: np.ndarray  # (55, 3) at frame K
    transforms: dict  # solver -> PartTransforms
    part_centroids: np.ndarray | None = None  # (P, 3) centroid of each part's mesh vertices at frame K


def view_raw_pair(seq: Sequence, k: int, cfg: PrepareConfig = PrepareConfig()) -> FrameView:
    """Annotate pair (k, k+1) of a raw sequence with the configured solver, and solve both."""
    rec, ma, mb, vpart = annotate_raw_pair(seq, k, cfg)
    both = {s: solve_part_transforms(ma, mb, s, vpart, cfg.annotate.min_part_vertices) for s in SOLVERS}
    return FrameView(seq.seq_id, k, rec, ma.joints, both, part_centroids(ma.vertices, vpart))


def part_centroids(vertices: np.ndarray, vertex_part: np.ndarray) -> np.ndarray:
    """Centroid (P, 3) of each part's mesh vertices (NaN for a part without vertices)."""
    counts = np.bincount(vertex_part, minlength=sk.NUM_PARTS).astype(float)
    sums = np.stack([np.bincount(vertex_part, vertices[:, c], minlength=sk.NUM_PARTS) for c in range(3)], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / counts[:, None]


def moved_mm(T: np.ndarray, point: np.ndarray) -> float:
    """How far a (4, 4) transform moves a point, mm."""
    return float(np.linalg.norm(displacement_at(T, point)) * 1000)


def resolve_sequence(path: Path, sequence: str | None) -> Sequence:
    """A raw sequence from a root (+ --sequence), a sequence folder, or a shard's source."""
    path = Path(path)
    if path.suffix == ".h5":
        a = read_attrs(path)
        src = Path(a.source_path)
        if not src.is_dir():
            raise UserError(f"{path}: its raw source {src} is not on this machine")
        return Sequence(a.sequence, src)
    if (path / "radar").is_dir():  # its id within the root that holds it, where one does
        if path.parent.name == "train":
            return Sequence(f"train/{path.name}", path)
        if path.parent.parent.name == "test":
            return Sequence(f"test/{path.parent.name}/{path.name}", path)
        return Sequence(path.name, path)
    root = MmBodyRoot(path)
    return root.sequence(sequence) if sequence else root.sequences[0]


def part_table(view: FrameView, solver: str = "kinematic", fps_hz: float = FRAME_RATE_HZ) -> list[dict]:
    """Rows per part: points; the part's own motion: how far its centroid and its joint
    moved (mm a frame; the centroid's speed in m/s at ``fps_hz``) and its rotation angle
    (deg a frame; about its own joint, the angle of R) and axis;
    the residual (mm); the translation of the transform as written about the radar's
    origin (mm, large for small motions far from the radar); and the difference to the
    other solver (rotation deg, translation mm)."""
    other = [s for s in SOLVERS if s != solver][0]
    A, B = view.transforms[solver], view.transforms[other]
    counts = np.bincount(view.record["part"], minlength=sk.NUM_PARTS)
    rows = []
    for p, name in enumerate(sk.PART_NAMES):
        row = {"part": name, "points": int(counts[p]), "valid": bool(A.valid[p])}
        if A.valid[p]:
            T = A.transforms[p]
            ang, axis = rotation_angle_axis(T)
            centroid = view.part_centroids[p] if view.part_centroids is not None else view.joints[sk.PART_JOINT[p]]
            row.update(
                angle_deg=ang,
                axis=axis.round(3).tolist(),
                centroid_moved_mm=moved_mm(T, centroid) if np.isfinite(centroid).all() else float("nan"),
                centroid_speed_m_s=(
                    moved_mm(T, centroid) / 1000 * fps_hz if np.isfinite(centroid).all() else float("nan")
                ),
                joint_moved_mm=moved_mm(T, view.joints[sk.PART_JOINT[p]]),
                origin_translation_mm=float(np.linalg.norm(T[:3, 3]) * 1000),
                residual_mm=float(A.residual_mm[p]),
            )
        if A.valid[p] and B.valid[p]:
            dR = A.transforms[p][:3, :3] @ B.transforms[p][:3, :3].T
            row["diff_rot_deg"] = float(np.degrees(np.linalg.norm(sk.rotation_to_axis_angle(dR))))
            row["diff_trans_mm"] = float(np.linalg.norm(A.transforms[p][:3, 3] - B.transforms[p][:3, 3]) * 1000)
        rows.append(row)
    return rows


def format_part_table(rows: list[dict], solver: str) -> str:
    other = [s for s in SOLVERS if s != solver][0]
    head = (
        f"{'part':16s} {'pts':>4s} {'centroid mm':>11s} {'m/s':>5s} {'joint mm':>8s} {'angle°':>7s} {'axis':>22s} "
        f"{'resid mm':>9s} {'t@origin mm':>11s} {'Δrot° vs ' + other:>15s} {'Δtrans mm':>9s}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        if not r["valid"]:
            lines.append(f"{r['part']:16s} {r['points']:4d}  invalid (too few vertices or degenerate fit)")
            continue
        lines.append(
            f"{r['part']:16s} {r['points']:4d} {r['centroid_moved_mm']:11.1f} {r['centroid_speed_m_s']:5.2f} "
            f"{r['joint_moved_mm']:8.1f} "
            f"{r['angle_deg']:7.2f} {str(r['axis']):>22s} {r['residual_mm']:9.2f} "
            f"{r['origin_translation_mm']:11.1f} {r.get('diff_rot_deg', float('nan')):15.3f} "
            f"{r.get('diff_trans_mm', float('nan')):9.2f}"
        )
    lines.append(
        "centroid / joint mm: how far the part's mesh centroid and its joint moved in the frame (its own motion; "
        "m/s: the centroid's speed); angle: its rotation in the frame; "
        "t@origin: the transform's translation about the radar origin, not a distance moved"
    )
    return "\n".join(lines)


def _part_colours(part: np.ndarray) -> np.ndarray:
    # deferred: loads matplotlib (1.6 s to import), which mmflow's other commands do not need
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    return np.asarray(cmap(np.asarray(part, np.int64) % 20))[..., :3]


#: Orthographic views: name -> (horizontal axis, vertical axis, title).
VIEWS = {"front": (0, 2, "front (X-Z)"), "top": (0, 1, "top (X-Y)"), "side": (1, 2, "side (Y-Z)")}
#: Flow arrows are drawn this many times their length, so that millimetres show.
ARROW_GAIN = 5.0


#: What ``mmflow inspect --plot`` colours the returns by: their part, or one of the ground
#: truth's confidence fields (``mmflow_data.confidence``), drawn in mm.
COLOUR_BY = ("part", "gt_error_bound_m", "label_margin_m")


def draw_view(
    ax,
    points: np.ndarray,
    part: np.ndarray,
    flow: np.ndarray,
    joints: np.ndarray | None,
    view: str,
    limits=None,
    scale: tuple[np.ndarray, float] | None = None,
):
    """One orthographic view: points coloured by part (or with ``scale`` = (values (N,)
    mm, top of the colour scale mm) by those values), flow arrows (x ARROW_GAIN) kept
    inside the axes, the body skeleton when ``joints`` (55, 3) are given. ``limits``
    ((x0, x1), (y0, y1)) fixes the axes (an animation), else they fit points and arrows.
    Returns the scatter."""
    i, j, name = VIEWS[view]
    if scale is None:
        dots = ax.scatter(points[:, i], points[:, j], c=_part_colours(part), s=6)
    else:
        dots = ax.scatter(points[:, i], points[:, j], c=scale[0], cmap="viridis", vmin=0.0, vmax=scale[1], s=6)
    ax.quiver(
        points[:, i],
        points[:, j],
        flow[:, i],
        flow[:, j],
        angles="xy",
        scale_units="xy",
        scale=1.0 / ARROW_GAIN,
        width=0.002,
        color="k",
        alpha=0.6,
        clip_on=True,
    )
    if joints is not None:
        for a, b in sk.BONES[sk.BODY_BONE_MASK]:
            ax.plot(joints[[a, b], i], joints[[a, b], j], "-", color="0.3", lw=1)
    if limits is None:
        tips = np.concatenate([points, points + ARROW_GAIN * flow] + ([joints[:22]] if joints is not None else []))
        lo, hi = tips.min(axis=0) - 0.05, tips.max(axis=0) + 0.05
        limits = ((lo[i], hi[i]), (lo[j], hi[j]))
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_aspect("equal")
    ax.set_title(f"{name}  (arrows x{ARROW_GAIN:g})")
    ax.set_xlabel("XYZ"[i] + " (m)")
    ax.set_ylabel("XYZ"[j] + " (m)")
    return dots


def part_legend(fig, parts_present) -> None:
    """A legend of the part colours for the parts present."""
    # deferred: loads matplotlib (1.6 s to import), which mmflow's other commands do not need
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], marker="o", ls="", color=_part_colours(np.array([p]))[0], label=sk.PART_NAMES[p])
        for p in sorted(set(int(x) for x in parts_present))
    ]
    fig.legend(handles=handles, loc="lower center", ncol=min(10, max(1, len(handles))), fontsize=7, frameon=False)


def plot_frame(
    view: FrameView, out_png: Path, flow_key: str = "flow", title: str | None = None, colour_by: str = "part"
) -> Path:
    """Three orthographic views (PC1 by part with a legend, or by one of COLOUR_BY's
    confidence fields with a colour bar; flow arrows, skeleton) and a histogram of flow
    magnitude (or of that field), as one PNG."""
    plt = pyplot()
    p, f, part = view.record["points"], view.record[flow_key], view.record["part"]
    if colour_by != "part" and colour_by not in view.record:
        raise UserError(
            f"{view.sequence} pair {view.k}: no {colour_by} to colour by (gt_error_bound_m is derived "
            "for the rigid flow rule only)"
        )
    values = None if colour_by == "part" else np.asarray(view.record[colour_by], np.float64) * 1000
    vmax = None if values is None or not len(values) else max(float(np.percentile(values, 95)), 1e-3)
    fig, axes = plt.subplots(1, 4, figsize=(18, 5.4))
    for ax, name in zip(axes[:3], VIEWS):
        dots = draw_view(ax, p, part, f, view.joints, name, scale=None if values is None else (values, vmax))
    shown = np.linalg.norm(f, axis=1) * 1000 if values is None else values
    axes[3].hist(shown, bins=30, color="tab:blue")
    axes[3].set_xlabel("flow magnitude (mm per frame)" if values is None else f"{colour_by} (mm)")
    axes[3].set_ylabel("points")
    fig.suptitle(title or f"{view.sequence} frame {view.k}: {len(p)} points")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    if values is None:
        part_legend(fig, part)
    else:
        fig.colorbar(
            dots,
            ax=axes[:3].tolist(),
            location="bottom",
            shrink=0.5,
            pad=0.15,
            label=f"{colour_by} (mm; the colour scale ends at its 95th percentile)",
        )
    atomic_write(Path(out_png), lambda tmp: fig.savefig(tmp, format="png", dpi=90))
    plt.close(fig)
    return Path(out_png)


def ply_bytes(points: np.ndarray, colours: np.ndarray | None = None, edges: np.ndarray | None = None) -> bytes:
    """A binary little-endian PLY: vertices (N, 3) as float32, optional colours (N, 3) in
    [0, 1] as uchar red/green/blue, optional edges (E, 2) as int vertex1/vertex2 (a line
    set, as open3d and MeshLab read it)."""
    n = len(points)
    head = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {n}",
        "property float x",
        "property float y",
        "property float z",
    ]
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


def write_cloud_and_flow(out_ply: Path, points: np.ndarray, part: np.ndarray, flow: np.ndarray) -> tuple[Path, Path]:
    """The part-coloured cloud (out.ply) and the flow as a line set (out_flow.ply)."""
    out_ply = Path(out_ply)
    atomic_write(out_ply, ply_bytes(points, _part_colours(part)))
    n = len(points)
    flow_path = out_ply.with_name(out_ply.stem + "_flow.ply")
    atomic_write(
        flow_path,
        ply_bytes(np.concatenate([points, points + flow]), edges=np.stack([np.arange(n), np.arange(n) + n], 1)),
    )
    return out_ply, flow_path


def write_ply(view: FrameView, out_ply: Path) -> tuple[Path, Path]:
    """Write the part-coloured cloud (out.ply) and the flow as a line set (out_flow.ply)."""
    return write_cloud_and_flow(out_ply, view.record["points"], view.record["part"], view.record["flow"])


def shard_label_table(path: Path, k: int) -> str:
    """Points and mean flow per label of frame K of a shard that has no raw source to
    re-annotate (milliFlow), with the source's own label names."""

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


def parse_frame_range(text: str | None) -> tuple[int | None, int | None]:
    """'A:B' -> (A, B) (either may be empty); None -> every frame."""
    if not text:
        return None, None
    try:
        a, b = text.split(":")
        return (int(a) if a.strip() else None), (int(b) if b.strip() else None)
    except ValueError:
        raise UserError(f"--frames {text!r}: expected A:B (first frame, frame after the last)") from None


def shard_pairs(path: Path, frame_range: str | None = None):
    """(k, points, part, flow, joints or None) for every pair K -> K+1 of a shard within
    the range, from the shard's own data; joints from its raw meshes where they exist."""

    lo, hi = parse_frame_range(frame_range)
    src = Path(read_attrs(path).source_path)
    seq = Sequence("shard", src) if (src / "mesh").is_dir() else None
    sf = ShardFile(path)
    try:
        ks = [int(k) for k, f in zip(sf.ks, sf.has_flow) if f and (lo is None or k >= lo) and (hi is None or k < hi)]
        if not ks:
            raise UserError(f"{path}: no pair with flow in frames {frame_range or 'all'}")
        for k in ks:
            fr = sf.frame(k, ("points", "part", "part_coarse", "flow"))
            part = fr.get("part", fr.get("part_coarse", np.zeros(len(fr["points"]), np.uint8)))
            try:
                joints = seq.mesh(k).joints if seq is not None else None
            except MmBodyError:
                joints = None
            yield k, fr["points"], part, fr["flow"], joints
    finally:
        sf.close()


def animate_shard(
    path: Path,
    out: Path,
    frame_range: str | None = None,
    view: str = "front",
    size_in: tuple[float, float] = (6.0, 5.0),
    dpi: int = 80,
    fps: float = 10.0,
) -> Path:
    """The sequence of a shard as an animation, one frame per pair: the cropped cloud
    coloured by part, the skeleton and the flow arrows, in one fixed view. GIF (written
    with Pillow), or MP4 when ``out`` ends in .mp4 and ffmpeg is installed."""

    frames = [fr for fr in shard_pairs(path, frame_range) if len(fr[1])]
    if not frames:
        raise UserError(
            f"{path}: every pair{' in ' + frame_range if frame_range else ''} has an empty crop; nothing to animate"
        )
    allp = np.concatenate([p for _, p, *_ in frames])
    i, j, _ = VIEWS[view]
    lo, hi = allp.min(axis=0) - 0.15, allp.max(axis=0) + 0.15
    limits = ((lo[i], hi[i]), (lo[j], hi[j]))
    plt = pyplot()
    fig, ax = plt.subplots(figsize=size_in, dpi=dpi)
    images = []
    for k, p, part, f, joints in frames:
        ax.clear()
        draw_view(ax, p, part, f, joints, view, limits)
        ax.set_title(f"{Path(path).stem} pair ({k}, {k + 1}), {view}, arrows x{ARROW_GAIN:g}", fontsize=9)
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    out = Path(out)
    if out.suffix.lower() == ".mp4":
        if not shutil.which("ffmpeg"):
            raise UserError(f"{out}: MP4 needs ffmpeg, which is not installed here; write a .gif instead")
        return atomic_write(out, lambda tmp: _write_mp4(images, tmp, fps))
    return atomic_write(out, gif_bytes(images, fps))


def gif_bytes(images: list[np.ndarray], fps: float) -> bytes:
    """An animated, looping GIF of RGB frames (H, W, 3), through Pillow."""

    # deferred: loads PIL (0.3 s to import), which mmflow's other commands do not need
    from PIL import Image

    frames = [Image.fromarray(im) for im in images]
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return buf.getvalue()


def _write_mp4(images: list[np.ndarray], tmp: Path, fps: float) -> None:
    """RGB frames to an H.264 MP4 through ffmpeg (stdin raw video)."""

    h, w, _ = images[0].shape
    cmd = [
        "ffmpeg",
        "-y",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{w}x{h}",
        "-r",
        str(fps),
        "-i",
        "-",
        "-vf",
        "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        "-pix_fmt",
        "yuv420p",
        "-f",
        "mp4",
        str(tmp),
    ]
    subprocess.run(cmd, input=b"".join(im.tobytes() for im in images), check=True)


def write_ply_sequence(path: Path, out_dir: Path, frame_range: str | None = None) -> list[Path]:
    """One part-coloured PLY cloud (frame_K.ply) and one flow line set (frame_K_flow.ply)
    per pair of a shard, for open3d or MeshLab."""
    return [
        write_cloud_and_flow(Path(out_dir) / f"frame_{k}.ply", p, part, f)[0]
        for k, p, part, f, _ in shard_pairs(path, frame_range)
    ]
