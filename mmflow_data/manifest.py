"""The manifest of an export root: ``manifest.json`` (what was exported, from where, how,
and what was left out) and a README rendered from it alone.

The counts are those the writers returned, so they equal what was written (a test
counts the files). For OpenSceneFlow the manifest also measures the exported flow's
speed distribution against the two dynamic thresholds written as literals in their
evaluation (``src/utils/eval_metric.py``, ``src/utils/av2_eval.py``), which were set for
cars at 10 Hz, not for people filmed at 30 frames/s. What their code then reports was
found by running it on an export (their ``HDF5Dataset`` and metric functions, called as
their ``eval_only_step_`` calls them): see ``OSF_SCORING_NOTE``.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from . import __version__
from .files import real
from .markdown import table
from .shards import ShardAttrs

#: OpenSceneFlow's Version 1 metric (``evaluate_leaderboard``) calls a point dynamic when
#: its flow is at least this long (m per frame pair; 0.5 m/s at the 10 Hz of the driving
#: data it was written for). A literal in their code, not a setting.
OSF_DYNAMIC_THRESHOLD_M = 0.05
#: Their Version 2 metric (``compute_bucketed_epe``) puts |flow| below this in its static
#: bucket (m per frame pair; the width of its 0-2 m speed buckets, also a literal).
OSF_V2_STATIC_BELOW_M = 0.04
#: What their scoring does with human motion, as their code behaved on an export of the
#: synthetic data (the zero-flow and ground-truth-plus-noise runs of docs/exports.md).
OSF_SCORING_NOTE = (
    "OpenSceneFlow's Version 1 (evaluate_leaderboard) calls a point dynamic at |flow| >= 0.05 m per frame, a "
    "literal in their code; every exported point is foreground (category PEDESTRIAN), so their EPE_BS is 0, and a "
    "frame without a dynamic point adds EPE_FD 0 to their mean over frames (their compute_epe of an empty set), so "
    "Three-way = (EPE_FD + EPE_FS) / 3, exactly EPE_FS / 3 when no point reaches 0.05 m. Their Version 2 "
    "(compute_bucketed_epe) counts |flow| below 0.04 m per frame as static, and its PEDESTRIAN Dynamic is NaN when "
    "no point reaches that. The share of points past each threshold is in flow_speed, per partition"
)
#: The frame rate that threshold was set for (frames/s).
OSF_FRAME_RATE_HZ = 10.0
#: Seconds a ``git rev-parse`` may take before the commit is recorded as unknown.
GIT_TIMEOUT_S = 5.0
#: Speed percentiles the OpenSceneFlow manifest states.
SPEED_PERCENTILES = (50, 90)

AXES = {
    "diff-json": "radar frame: X right, Y depth (boresight), Z up; radar at the origin",
    "milliflow": "radar frame: X right, Y depth (boresight), Z up; radar at the origin",
    "opensceneflow": "theirs: x forward, y left, z up (x' = Y, y' = -X, z' = Z of the radar frame)",
}
UNITS = {
    "diff-json": {
        "pc1/pc2 columns": "x, y, z (m), colour, velocity (m/s, as recorded), power (dB)",
        "gt_flow": "m per frame, K -> K+1",
    },
    "milliflow": {
        "pc1 columns": "x, y, z (m), intensity (power in dB for radar shards), body-part label 0-4 "
        "(r_arm, l_arm, r_leg, l_leg, body), loss mask (0: valid ground truth)",
        "pc2 columns": "x, y, z (m), intensity",
        "gt": "target positions p + s (m)",
    },
    "opensceneflow": {
        "lidar columns": "x, y, z (m), velocity (m/s, as recorded), power (dB)",
        "flow": "m per frame, K -> K+1",
        "pose, ego_motion": "identity (the radar is fixed)",
    },
}
LOADER = {
    "diff-json": "RadarHumanSceneFlowDataset(root_path='{dest}', partition='{train}', frame_rate={fps})",
    "milliflow": "ClipDataset(args, root='{dest}/', partition='{train}')  # milliFlow, with args.eval = True (their "
    "training mode, eval: False, fails in its own get_clip_item); "
    "MilliFlowSceneFlowDataset(root_path='{dest}', partition='{train}')  # the DiFF authors'",
    "opensceneflow": "HDF5Dataset('{dest}/{test}', eval=True)  # their eval.py: dataset_path={dest} data_mode={test}",
}


@dataclass
class PartitionCount:
    """What one partition of an export received."""

    samples: int = 0
    points: int = 0
    points_left_out: int = 0
    sequences: set = field(default_factory=set)
    speeds_mm: list = field(default_factory=list)  # |flow| of the valid exported points, mm per frame

    def add(self, sequence: str, points: int, left_out: int = 0, flow=None, valid=None) -> None:
        self.samples += 1
        self.points += points
        self.points_left_out += left_out
        self.sequences.add(sequence)
        if flow is not None:
            self.speeds_mm.append(np.linalg.norm(np.asarray(flow)[np.asarray(valid, bool)], axis=1) * 1000.0)


def source_commit() -> str | None:
    """The git commit of this package's checkout, or None when it is not one."""
    try:
        r = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT_S,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


def missing_doppler_notice(fmt: str, shard_attrs: dict[str, ShardAttrs]) -> str | None:
    """One line when the target's velocity column cannot hold measured Doppler."""
    without = sorted(f for f, a in shard_attrs.items() if not a.has_doppler)
    with_doppler = len(shard_attrs) - len(without)
    if fmt == "milliflow":
        return (
            (
                "milliFlow's layout has no Doppler column: the measured radial velocity of "
                f"{with_doppler} shard(s) is not exported"
            )
            if with_doppler
            else None
        )
    if not without:
        return None
    column = "pc1/pc2 column 4" if fmt == "diff-json" else "lidar column 3"
    return (
        f"{column} (velocity) is zero in {len(without)} of {len(shard_attrs)} shard(s): they hold no measured "
        f"Doppler (e.g. {without[0]}), so a Doppler prior built from it is zero"
    )


def speed_summary(speeds_mm: list, fps: float | None) -> dict | None:
    """Percentiles of |flow| (mm per frame and m/s), the shares of points that OpenSceneFlow's
    Version 1 and Version 2 metrics call dynamic, and the Version 1 threshold's speed
    (0.5 m/s) in mm per frame at this frame rate."""
    if not speeds_mm or not sum(len(s) for s in speeds_mm):
        return None
    v = np.concatenate(speeds_mm)
    out = {f"p{p}_mm_per_frame": float(np.percentile(v, p)) for p in SPEED_PERCENTILES}
    if fps:
        out.update({f"p{p}_m_per_s": out[f"p{p}_mm_per_frame"] * fps / 1000.0 for p in SPEED_PERCENTILES})
        out["their_threshold_at_this_rate_mm"] = OSF_DYNAMIC_THRESHOLD_M * OSF_FRAME_RATE_HZ / fps * 1000.0
    out["v1_dynamic_threshold_m"] = OSF_DYNAMIC_THRESHOLD_M
    out["v1_dynamic_share"] = float(np.mean(v >= OSF_DYNAMIC_THRESHOLD_M * 1000.0))
    out["v2_static_below_m"] = OSF_V2_STATIC_BELOW_M
    out["v2_dynamic_share"] = float(np.mean(v >= OSF_V2_STATIC_BELOW_M * 1000.0))
    return out


def _partition_entry(count: PartitionCount, fmt: str, fps: float | None) -> dict:
    entry = {
        "samples": count.samples,
        "points": count.points,
        "points_left_out": count.points_left_out,
        "sequences": sorted(count.sequences),
    }
    if fmt == "opensceneflow":
        entry["flow_speed"] = speed_summary(count.speeds_mm, fps)
    return entry


def ground_truth_rules(attrs) -> str:
    """How a shard's flow and part labels were made, in words (``mmflow prepare --flow --labels``;
    the source's own for an imported shard)."""
    if attrs.flow_rule is None:
        return f"the {attrs.source_format} source's own flow and labels"
    return f"flow {attrs.flow_rule}, labels {attrs.label_rule or 'bone'}"


def build_manifest(
    out_dir: Path, dest: Path, fmt: str, options: dict, shard_attrs: dict, counts: dict, rule: dict
) -> dict:
    """The manifest of one export (see the module); ``options``: the export's settings."""
    fpss = sorted({float(a.fps) for a in shard_attrs.values() if a.fps})
    fps = fpss[0] if len(fpss) == 1 else None
    folders = rule["folders"]
    nonfinite = sum(
        sum(len(r) if isinstance(r, list) else int(r) for r in a.nonfinite_rows_dropped.values())
        for a in shard_attrs.values()
    )
    notice = missing_doppler_notice(fmt, shard_attrs)
    return {
        "format": fmt,
        "dest": str(dest),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "package_version": __version__,
        "commit": source_commit(),
        "source": {
            "shards": str(real(out_dir)),
            "shard_files": len(shard_attrs),
            "source_format": sorted({a.source_format for a in shard_attrs.values()}),
            "has_doppler": all(a.has_doppler for a in shard_attrs.values()),
            "fps": fpss,
            "configs": sorted({"" if a.config is None else str(a.config) for a in shard_attrs.values()}),
            "ground_truth_rules": sorted({ground_truth_rules(a) for a in shard_attrs.values()}),
        },
        "options": options,
        "axes": AXES[fmt],
        "units": UNITS[fmt],
        "partition_rule": rule,
        "partitions": {part: _partition_entry(c, fmt, fps) for part, c in sorted(counts.items())},
        "left_out": {
            "points_without_valid_ground_truth": sum(c.points_left_out for c in counts.values()),
            "nonfinite_radar_rows_dropped_at_prepare": nonfinite,
        },
        "notes": [notice] if notice else [],
        "their_scoring": OSF_SCORING_NOTE if fmt == "opensceneflow" else None,
        "loader": LOADER[fmt].format(
            dest=dest, fps=fps if fps else "FPS", train=folders.get("train", "train"), test=folders.get("test", "test")
        ),
    }


def _speed_lines(part: str, s: dict | None) -> list[str]:
    if not s:
        return []
    line = (
        f"- `{part}`: |flow| p50 {s['p50_mm_per_frame']:.1f} mm per frame, p90 {s['p90_mm_per_frame']:.1f}; "
        f"{100 * s['v1_dynamic_share']:.2f} % of points reach Version 1's 0.05 m, "
        f"{100 * s['v2_dynamic_share']:.2f} % Version 2's 0.04 m."
    )
    if "p50_m_per_s" in s:
        line += (
            f" That is {s['p50_m_per_s']:.2f} / {s['p90_m_per_s']:.2f} m/s; their threshold's speed (0.5 m/s) "
            f"is {s['their_threshold_at_this_rate_mm']:.1f} mm per frame at this frame rate."
        )
    return [line]


def render_readme(m: dict) -> str:
    """README.md of an export root, from its manifest alone."""
    lines = [
        f"# mmflow export ({m['format']})",
        "",
        f"From the shards `{m['source']['shards']}` ({m['source']['shard_files']} shard files, "
        f"{', '.join(m['source']['source_format'])}; frame rate {m['source']['fps']} frames/s) by mmflow "
        f"{m['package_version']} (commit {m['commit'] or 'unknown'}) on {m['created']}.",
        "",
        f"Axes: {m['axes']}.",
        "",
        f"Ground truth: {'; '.join(m['source'].get('ground_truth_rules', [])) or 'as the shards hold it'}.",
        "",
    ]
    lines += [f"- {k}: {v}" for k, v in m["units"].items()] + [""]
    lines += table(
        ["partition", "samples", "points", "left out", "sequences"],
        [
            [f"`{p}`", e["samples"], e["points"], e["points_left_out"], len(e["sequences"])]
            for p, e in m["partitions"].items()
        ],
        align=["left", "right", "right", "right", "right"],
    )
    rule = m["partition_rule"]
    lines += [
        "",
        f"val: {rule['val']}" + (f" ({', '.join(rule['val_sequences'])})." if rule["val_sequences"] else "."),
        f"Folders: {', '.join(f'{k} -> {v}' for k, v in rule['folders'].items())}.",
        "",
        f"Left out: {m['left_out']['points_without_valid_ground_truth']} points without valid ground truth, "
        f"{m['left_out']['nonfinite_radar_rows_dropped_at_prepare']} non-finite radar rows (at prepare).",
        "",
    ]
    lines += [f"Note: {n}." for n in m["notes"]] + ([""] if m["notes"] else [])
    speeds = [line for p, e in m["partitions"].items() for line in _speed_lines(p, e.get("flow_speed"))]
    if speeds:
        lines += ["Flow speeds against OpenSceneFlow's dynamic thresholds:", ""] + speeds + [""]
    if m.get("their_scoring"):
        lines += [m["their_scoring"] + ".", ""]
    lines += ["Loader:", "", "```python", m["loader"], "```", ""]
    return "\n".join(lines)
