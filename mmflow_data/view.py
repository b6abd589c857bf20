"""``mmflow view``: one sequence of a shard as a self-contained interactive HTML page.

The page embeds its script and the sequence's data (JSON, millimetres), so it opens from
disk in any current browser with no server and no network. It draws on a 2D canvas (an
orthographic view that the mouse turns and zooms): plotly.js, the first choice, took
4.3-5.3 s to open a bare 430-point 3D scatter in headless Chromium on 2 cores (its 4.9 MB
parsed, then WebGL in software), above the 3 s the page must open in. It has a frame slider with
play/pause, a 3D scatter of the returns coloured by part (the legend toggles parts),
|flow|, ``gt_error_bound_m``, ``label_margin_m`` or a prediction's error; flow arrows for
the ground truth, the Doppler prior and a prediction at a stated scale; the SMPL-X
skeleton where the raw meshes are at hand; hover text with the return's part, flow,
bound, margin and its part's transform; and a per-part table of the current pair.

``view_data`` (arrays -> a JSON-able dict) is apart from ``render_view`` (dict -> HTML),
so the page's data can be checked against the shard without a browser.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import rigid
from . import skeleton as sk
from .arbe import FRAME_RATE_HZ
from .errors import UserError
from .files import atomic_write, real
from .mmbody import MmBodyError, Sequence
from .predictions import Predictions, frame_flow
from .shards import ShardFile, read_attrs, shard_root

#: Decimals kept of every length in the page (mm): 0.01 mm, far below the radar's
#: resolution, and it keeps a 60-frame sequence's data under 2 MB.
MM_DECIMALS = 2
#: Flow arrows are drawn this many times their length by default: a 5 mm flow of a frame
#: at 30 Hz would be invisible beside a 1.8 m body.
DEFAULT_ARROW_SCALE = 10.0
#: The joints the skeleton is drawn with: the body's 22 (pelvis to wrists), the ends of
#: ``skeleton.BONES[BODY_BONE_MASK]``; the hands' and face's 33 would clutter a 450-return cloud.
BODY_JOINTS = int(sk.BONES[sk.BODY_BONE_MASK].max()) + 1
#: The ``--frames`` spec of a range, the same one ``mmflow inspect`` reads.
FRAME_RANGE_HELP = "A:B, the first frame K and the frame after the last (either may be left out)."


def _mm(values) -> list | None:
    """Metres -> nested lists of mm rounded to MM_DECIMALS (None stays None; NaN -> None)."""
    if values is None:
        return None
    a = np.round(np.asarray(values, np.float64) * 1000.0, MM_DECIMALS)
    return [None if not np.isfinite(v) else float(v) for v in a] if a.ndim == 1 else [_row(r) for r in a]


def _row(r: np.ndarray) -> list | None:
    return [float(v) for v in r] if np.isfinite(r).all() else None


def part_motion(
    transforms: np.ndarray,
    valid: np.ndarray,
    residual_mm: np.ndarray | None,
    points: np.ndarray,
    part: np.ndarray,
    fps_hz: float,
) -> list[dict]:
    """Per part (P entries) its motion K -> K + 1 as a person reads it (``mmflow_data.rigid``):
    the rotation (degrees a frame) and its unit axis in the radar frame; the displacement
    of the centroid of its returns (``points`` (N, 3) m, labelled ``part`` (N,)) in mm a
    frame, with its speed in m/s at ``fps_hz``, which under the rigid rule is the mean flow
    of those returns (None without returns); the mesh residual (mm); and the SE(3)'s own
    translation, written about the radar's origin (``origin_translation_mm``)."""
    out = []
    for p, (T, ok) in enumerate(zip(transforms, valid)):
        ok = bool(ok) and bool(np.isfinite(T).all())
        res = None if residual_mm is None or not np.isfinite(residual_mm[p]) else round(float(residual_mm[p]), 3)
        entry = {"valid": ok, "residual_mm": res}
        if ok:
            angle, axis = rigid.rotation_angle_axis(T)
            mine = np.asarray(points, np.float64)[np.asarray(part) == p]
            moved = rigid.displacement_at(T, mine.mean(axis=0)) if len(mine) else None
            entry.update(
                angle_deg=round(angle, 3),
                axis=[round(float(a), 4) for a in axis],
                centroid_moved_mm=None if moved is None else _row(np.round(moved * 1000.0, MM_DECIMALS)),
                centroid_speed_m_s=None if moved is None else round(float(np.linalg.norm(moved) * fps_hz), 4),
                origin_translation_mm=_row(np.round(T[:3, 3] * 1000.0, MM_DECIMALS)),
            )
        out.append(entry)
    return out


def _frame_entry(fr: dict, joints: np.ndarray | None, predicted: np.ndarray | None, fps_hz: float) -> dict:
    """One frame of the page: its returns and, where the pair K -> K + 1 was annotated,
    flows, bounds and part motions (mm; speeds at ``fps_hz``)."""
    n = len(fr.get("points", ()))
    part = fr.get("part", fr.get("part_coarse", np.zeros(n, np.uint8)))
    entry = {
        "k": fr["k"],
        "has_flow": bool(fr["has_flow"] and "flow" in fr),
        "points": _mm(fr.get("points", np.zeros((0, 3)))),
        "part": [int(p) for p in part],
        "prior": _mm(fr.get("prior_doppler")),
        "margin": _mm(fr.get("label_margin_m")),
        "joints": None if joints is None else _mm(joints[:BODY_JOINTS]),
    }
    if entry["has_flow"]:
        entry["flow"] = _mm(fr["flow"])
        entry["flow_valid"] = [bool(v) for v in fr.get("flow_valid", np.ones(n, bool))]
        entry["bound"] = _mm(fr.get("gt_error_bound_m"))
        if "part_transforms" in fr:
            entry["parts"] = part_motion(
                fr["part_transforms"],
                fr["part_valid"],
                fr.get("part_residual_mm"),
                fr.get("points", np.zeros((0, 3))),
                part,
                fps_hz,
            )
    if predicted is not None:
        entry["predicted"] = _mm(predicted)
    return entry


def view_data(shard: Path, frame_range: str | None = None, predictions: Path | None = None) -> dict:
    """The page's data for the frames of ``shard`` in ``frame_range`` (``A:B``), with a
    predictions file's flow where given (refused when it was made from another shard)."""
    from .inspection import parse_frame_range  # deferred: inspection pulls in the annotation

    shard = Path(shard)
    attrs = read_attrs(shard)
    pred = _predictions_for(Path(predictions), shard) if predictions is not None else None
    lo, hi = parse_frame_range(frame_range)
    src = Path(attrs.source_path) if attrs.source_path else None
    seq = Sequence("view", src) if src is not None and (src / "mesh").is_dir() else None
    sf = ShardFile(shard)
    try:
        ks = [int(k) for k in sf.ks if (lo is None or k >= lo) and (hi is None or k < hi)]
        if not ks:
            raise UserError(
                f"{shard}: no frame in --frames {frame_range} (the shard holds frames {int(sf.ks[0])} to "
                f"{int(sf.ks[-1])})"
            )
        frames = []
        for k in ks:
            got = pred.pair(attrs.sequence, k) if pred is not None else None
            flow = None if got is None else frame_flow(got)
            frames.append(_frame_entry(sf.frame(k), _joints(seq, k), flow, attrs.fps or FRAME_RATE_HZ))
    finally:
        sf.close()
    part_names = list(attrs.part_names or attrs.coarse_names or ("return",))
    return {
        "sequence": attrs.sequence,
        "split": attrs.split,
        "shard": str(shard),
        "fps": attrs.fps,
        "part_names": part_names,
        "bones": sk.BONES[sk.BODY_BONE_MASK].tolist(),
        "prediction": None if pred is None else pred.info.method,
        "arrow_scale": DEFAULT_ARROW_SCALE,
        "frames": frames,
    }


def _joints(seq: Sequence | None, k: int) -> np.ndarray | None:
    if seq is None:
        return None
    try:
        return seq.mesh(k).joints
    except MmBodyError:  # a frame whose mesh is gone or unreadable: drawn without its skeleton
        return None


def _predictions_for(path: Path, shard: Path) -> Predictions:
    """The predictions file, refused in one line unless it was made from this very shard."""
    pred = Predictions(path)
    root = shard_root(shard)
    if root is None:
        raise UserError(f"{shard}: not inside a shard folder with index.json, so no predictions file can match it")
    pred.check_files(root, [str(real(shard).relative_to(real(root)))])
    return pred


def embedded_json(data: dict) -> str:
    """``data`` as JSON that is safe inside a <script> element."""
    return json.dumps(data, separators=(",", ":")).replace("</", "<\\/")


def render_view(data: dict) -> str:
    """The self-contained HTML page of ``view_data``'s dict."""
    title = f"{data['sequence']} ({data['split']})"
    return (
        VIEW_TEMPLATE.replace("__TITLE__", _escape(title))
        .replace("__DATA__", embedded_json(data))
        .replace("__SCRIPT__", Path(__file__).with_name("view.js").read_text())
    )


def read_embedded(html: str) -> dict:
    """The data dict a page made by ``render_view`` embeds (for checks and other tools)."""
    start = html.index(DATA_OPEN) + len(DATA_OPEN)
    return json.loads(html[start : html.index("</script>", start)])


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


DATA_OPEN = '<script type="application/json" id="mmflow-view-data">'
VIEW_TEMPLATE = (
    """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>mmflow view: __TITLE__</title>
<style>
body{font-family:system-ui,sans-serif;margin:0;display:flex;height:100vh}
#side{width:380px;padding:10px;overflow:auto;border-right:1px solid #ddd;font-size:13px}
#main{flex:1;min-width:0;display:flex;flex-direction:column}
#title{font-size:13px;text-align:center;padding:4px}
#canvas{flex:1;width:100%;min-height:0;cursor:grab}
#tip{position:fixed;display:none;background:#fff;border:1px solid #999;padding:4px 6px;font-size:12px;
pointer-events:none;box-shadow:0 1px 4px #0003}
table{border-collapse:collapse;width:100%}td,th{padding:1px 4px;text-align:right}
td:first-child,th:first-child{text-align:left;white-space:nowrap}tr.invalid{color:#aaa}
.swatch{display:inline-block;width:10px;height:10px;border-radius:5px;margin:0 4px}
label.off{color:#aaa}fieldset{border:1px solid #ddd;margin:6px 0}
#colour-bar{display:none;margin-top:4px}#bar-gradient{height:10px}
#bar-lo{float:left}#bar-hi{float:right}
</style>
<script>window.mmflowErrors=[];addEventListener("error",e=>window.mmflowErrors.push(String(e.message)));</script>
"""
    + DATA_OPEN
    + """__DATA__</script>
</head><body>
<div id="side">
<h3>__TITLE__</h3>
<div><button id="play">play</button> <input id="frame" type="range" min="0" value="0" step="1" style="width:200px">
<span id="frame-label"></span></div>
<fieldset><legend>colour</legend><select id="colour">
<option value="part">part</option><option value="flow">|flow| (mm)</option>
<option value="bound">gt_error_bound_m (mm)</option><option value="margin">label_margin_m (mm)</option>
<option value="error">prediction error (mm)</option></select>
<div id="colour-bar"><div id="bar-gradient"></div><span id="bar-lo"></span><span id="bar-hi"></span></div>
</fieldset>
<fieldset><legend>layers</legend>
<label id="l-gt"><input id="show-gt" type="checkbox" checked> ground-truth flow (black)</label><br>
<label id="l-prior"><input id="show-prior" type="checkbox"> Doppler prior (red)</label><br>
<label id="l-pred"><input id="show-pred" type="checkbox"> prediction (blue)</label><br>
<label id="l-skeleton"><input id="show-skeleton" type="checkbox" checked> skeleton</label><br>
arrows &times; <input id="arrow-scale" type="number" min="0.1" step="1" style="width:60px"> their length
<div id="arrow-note"></div>
</fieldset>
<div id="status"></div>
<p>Drag to turn, wheel to zoom, point at a return for its values. Untick a part to hide it.</p>
<table id="parts"><thead><tr><th>part</th><th>returns</th><th>turn °/frame</th><th>axis</th><th>centroid mm/frame</th>
<th>m/s</th><th>residual mm</th></tr>
</thead><tbody></tbody></table>
</div>
<div id="main"><div id="title"></div><canvas id="canvas"></canvas></div>
<div id="tip"></div>
<script>__SCRIPT__</script>
</body></html>
"""
)


def write_view(shard: Path, out: Path, frame_range: str | None = None, predictions: Path | None = None) -> dict:
    """Write the page of ``shard`` to ``out`` (atomically); returns its data dict."""
    data = view_data(shard, frame_range, predictions)
    atomic_write(Path(out), render_view(data))
    return data
