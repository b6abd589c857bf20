"""Statistics of a shard folder, the ground truth's own error against the synthetic
truth (fidelity), and the Doppler check (sign and effective frame rate fitted on data)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from . import skeleton as sk
from .annotate import (
    LABEL_RULES,
    SOLVERS,
    apply_transforms,
    blend_flow,
    error_terms,
    flow_from_parts,
    joint_distance,
    label_parts,
    mesh_flow,
)
from .body_model import read_skin_weights
from .doppler import DopplerFit, fit_doppler, radial_directions
from .errors import UserError
from .mmbody import MmBodyRoot, Sequence, read_npz
from .prepare import (
    PrepareConfig,
    annotate_raw_pair,
    body_surface,
    reference_vertex_parts,
    surface_pair_flow,
    with_root_body_model,
)
from .shards import ShardAttrs, ShardDataset, read_attrs
from .surface import cell_hits, surface_labels


def _summary(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {"n": 0}
    return {
        "n": int(len(x)),
        "min": float(np.min(x)),
        "mean": float(np.mean(x)),
        "median": float(np.median(x)),
        "p95": float(np.percentile(x, 95)),
        "max": float(np.max(x)),
    }


def label_names(attrs: ShardAttrs) -> tuple[str, list[str]]:
    """Which per-point label field a shard's points are counted by, and its names: the
    body part (mmBody) or, without parts, the source's own classes (milliFlow's labels)."""
    if attrs.part_names:
        return "part", list(attrs.part_names)
    return "part_coarse", list(attrs.label_names or attrs.coarse_names)


def refuse_mixed_versions(ds: ShardDataset) -> None:
    """UserError naming the shard whose schema version is not the folder's newest: the
    statistics pool datasets that only some versions hold (a schema 3 shard has no error
    bound), so they describe one version's shards."""
    versions = {rel: read_attrs(ds.out_dir / rel).schema_version for rel in sorted({s["file"] for s in ds.samples})}
    newest = max(versions.values(), default=None)
    odd = next((rel for rel, v in versions.items() if v != newest), None)
    if odd is not None:
        raise UserError(
            f"{ds.out_dir / odd}: shard schema version {versions[odd]} among shards of version {newest}; "
            "re-run 'mmflow prepare' to redo it"
        )


def shard_stats(out_dir: Path) -> dict:
    """Samples per split, points per sample, flow magnitude (mm), counts per part (or per
    label, with the source's own names), and, where the synthetic truth is stored, the
    ground truth's own error per part (mm)."""

    ds = ShardDataset(out_dir)
    refuse_mixed_versions(ds)
    field, names = label_names(ds.attrs()) if len(ds) else ("part", list(sk.PART_NAMES))
    splits: dict[str, int] = {}
    npts, mags, errs, err_part, bounds = [], [], [], [], []
    conf: dict[str, list] = {"gt_error_bound_m": [], "label_margin_m": [], "part": []}
    counts = np.zeros(len(names), np.int64)
    for i in range(len(ds)):
        s = ds[i]
        splits[ds.samples[i]["split"]] = splits.get(ds.samples[i]["split"], 0) + 1
        npts.append(len(s["pc1"]))
        mags.append(np.linalg.norm(s["flow"][s["flow_valid"]], axis=1) * 1000)
        if field in s and len(names):
            counts += np.bincount(s[field], minlength=len(names))[: len(names)]
        has_bound = "gt_error_bound_m" in s and "label_margin_m" in s
        if has_bound:
            for key in conf:
                conf[key].append(s[key][s["flow_valid"]])
        if "flow_true" in s:
            e = np.linalg.norm(s["flow"] - s["flow_true"], axis=1) * 1000
            errs.append(e[s["flow_valid"]])
            err_part.append(s["part"][s["flow_valid"]])
            if has_bound:
                bounds.append(conf["gt_error_bound_m"][-1] * 1000)
    out = {
        "samples": splits,
        "points_per_sample": _summary(np.array(npts)),
        "flow_magnitude_mm": _summary(np.concatenate(mags) if mags else np.zeros(0)),
        "points_per_" + ("part" if field == "part" else "label"): dict(zip(names, counts.tolist())),
    }
    if errs:
        e, ep = np.concatenate(errs), np.concatenate(err_part)
        solver = ds.attrs().solver or "?"
        out["groundtruth_error_mm"] = {
            solver: {
                "all": _summary(e),
                **{sk.PART_NAMES[p]: _summary(e[ep == p]) for p in range(sk.NUM_PARTS) if np.any(ep == p)},
            }
        }
        if bounds:
            out["gt_error_bound_coverage"] = bound_coverage(e, np.concatenate(bounds), ep)
    if conf["part"]:
        out["gt_confidence"] = confidence_summary({k: np.concatenate(v) for k, v in conf.items()})
    return out


def confidence_summary(cat: dict) -> dict:
    """Distributions of gt_error_bound_m and label_margin_m (both in mm here) over the
    valid returns, overall and per part."""
    bound, margin, part = cat["gt_error_bound_m"] * 1000, cat["label_margin_m"] * 1000, cat["part"]
    per_part = {
        sk.PART_NAMES[p]: {
            "gt_error_bound_mm": _summary(bound[part == p]),
            "label_margin_mm": _summary(margin[part == p]),
        }
        for p in range(sk.NUM_PARTS)
        if np.any(part == p)
    }
    return {"all": {"gt_error_bound_mm": _summary(bound), "label_margin_mm": _summary(margin)}, "per_part": per_part}


def bound_coverage(error_mm: np.ndarray, bound_mm: np.ndarray, part: np.ndarray) -> dict:
    """Share (%) of returns whose true annotation error is at most their gt_error_bound_m,
    overall and per part, with the bound's median (mm) beside the error's."""

    def one(m):
        return {
            "coverage_pct": float(np.mean(error_mm[m] <= bound_mm[m]) * 100),
            "returns": int(m.sum()),
            "median_bound_mm": float(np.median(bound_mm[m])),
            "median_error_mm": float(np.median(error_mm[m])),
        }

    every = np.ones(len(error_mm), bool)
    return {
        "all": one(every),
        "per_part": {sk.PART_NAMES[p]: one(part == p) for p in range(sk.NUM_PARTS) if np.any(part == p)},
    }


class _SequenceParts:
    """``parts(seq)``: the sequence's vertex parts, computed once per sequence."""

    def __init__(self, cfg: PrepareConfig):
        self.skin = read_skin_weights(cfg.body_model)
        self.done: dict[str, np.ndarray | None] = {}

    def __call__(self, seq: Sequence):
        if seq.seq_id not in self.done:
            self.done[seq.seq_id] = reference_vertex_parts(seq, self.skin)
        return self.done[seq.seq_id]


def groundtruth_fidelity(
    raw_root: Path, cfg: PrepareConfig = PrepareConfig(), max_pairs: int = 200, solvers=SOLVERS
) -> dict:
    """Error |s_i - true displacement| (mm) of each solver's ground truth on synthetic data
    with a truth sidecar, overall and per part, over up to ``max_pairs`` pairs."""

    pairs = _truth_pairs(raw_root, max_pairs)
    cfg = with_root_body_model(cfg, raw_root)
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
        out[solver] = {
            "all": _summary(e),
            **{sk.PART_NAMES[p]: _summary(e[ep == p]) for p in range(sk.NUM_PARTS) if np.any(ep == p)},
        }
    return {"pairs": len(pairs), "flow_rule": cfg.annotate.flow, "label_rule": cfg.annotate.labels, "solvers": out}


#: Distance-to-joint bins (m) of the decomposition.
JOINT_DISTANCE_BINS_M = (0.0, 0.05, 0.10, 0.15, np.inf)
#: The goals of the better flow: its median at most this many times the offset term's,
#: and its p95 this share below P95_BEFORE_MM, the rigid rule's p95 (mm) on the fidelity fixture.
MEDIAN_GOAL_TIMES_OFFSET, P95_BEFORE_MM, P95_GOAL_CUT = 1.5, 7.75, 0.30


def pair_error_terms(seq: Sequence, k: int, cfg: PrepareConfig, vertex_part: np.ndarray) -> dict | None:
    """One synthetic pair against its truth (mm, per valid body return): the rigid rule's
    error terms with the paper's nearest-bone labels (``annotate.error_terms``) and the
    label term with the configured labels; the error of every flow rule (the rigid rule
    with either label rule, mesh, blend and, with a body model, surface) and of the stored
    flow; each label rule's labels, the true part, joint distance, label margin and the
    stored bound. None without a truth sidecar."""

    rec, ma, mb, _ = annotate_raw_pair(seq, k, cfg, vertex_part)
    if "flow_true" not in rec:
        return None
    surface = read_npz(seq.truth_path(k), ["surface_point"])["surface_point"][rec["raw_index"]]
    transforms, part_valid = rec["part_transforms"], rec["part_valid"]  # the solver's, as annotate_raw_pair solved
    true_part = vertex_part[cKDTree(ma.vertices).query(surface)[1]]
    y_all = rec["points"]
    labels = {"bone": label_parts(y_all, ma.joints)[0].astype(np.int64)}
    body = body_surface(cfg, vertex_part) if cfg.body_model else None
    if cfg.annotate.labels == "surface":
        labels["surface"] = rec["part"].astype(np.int64)
    elif body is not None:  # as prepare labels the frame: the Doppler's choice, else the range's, else the bone's
        seen, found = surface_labels(y_all, cell_hits(y_all, ma.vertices, body.faces), body.faces, body.vertex_part)
        paired = surface_pair_flow(rec, ma, mb, cfg, body)
        labels["surface"] = np.where(paired.found, paired.part, np.where(found, seen, labels["bone"]))
    ok = rec["flow_valid"] & part_valid[true_part] & np.logical_and.reduce([part_valid[v] for v in labels.values()])
    y, d = y_all[ok], rec["flow_true"][ok]
    labels = {rule: v[ok] for rule, v in labels.items()}
    terms = error_terms(y, labels["bone"], true_part[ok], surface[ok], d, transforms)
    rigid = {rule: flow_from_parts(y, v, transforms, part_valid)[0] for rule, v in labels.items()}
    mesh = mesh_flow(y, ma.vertices, mb.vertices, cfg.annotate.mesh_flow_k)
    dist = joint_distance(y, ma.joints)
    flows = {"rigid": rigid["bone"], "mesh": mesh, "blend": blend_flow(rigid["bone"], mesh, dist)}
    if body is not None:
        flows["rigid_surface_labels"] = rigid["surface"]
        if cfg.annotate.flow == "surface":  # the stored flow is the surface rule's
            flows["surface"] = rec["flow"][ok]
        else:  # as prepare would make it: the rigid rule where no hit had weight
            seen_flow = surface_pair_flow(rec, ma, mb, cfg, body)
            fallback = rigid.get(cfg.annotate.labels, rigid["bone"])
            flows["surface"] = np.where(seen_flow.found[ok, None], seen_flow.flow[ok], fallback)
    out = {f"term_{name}": np.linalg.norm(v, axis=1) * 1000 for name, v in terms.items()}
    if "surface" in labels:  # the label term (T_p - T_q) y with the surface rule's labels p
        wrong_motion = apply_transforms(transforms[labels["surface"]], y) - apply_transforms(
            transforms[true_part[ok]], y
        )
        out["term_label_surface_labels"] = np.linalg.norm(wrong_motion, axis=1) * 1000
    out.update({f"flow_{name}": np.linalg.norm(v - d, axis=1) * 1000 for name, v in flows.items()})
    out["stored_error"] = np.linalg.norm(rec["flow"][ok] - d, axis=1) * 1000
    out.update({f"part_{rule}": v for rule, v in labels.items()})
    out.update(
        part=rec["part"][ok], true_part=true_part[ok], joint_distance_m=dist, label_margin_m=rec["label_margin_m"][ok]
    )
    if "gt_error_bound_m" in rec:
        out["bound_mm"] = rec["gt_error_bound_m"][ok] * 1000
    return out


def fidelity_decomposition(
    raw_root: Path, cfg: PrepareConfig = PrepareConfig(), max_pairs: int = 200, solvers=SOLVERS
) -> dict:
    """Per solver: the ground truth's error against the synthetic truth split into its
    causes (wrong label, non-rigid skin, the return's offset; ``annotate.error_terms``),
    overall, per part and per distance to the nearest joint; and the errors of the rigid,
    mesh and blend flows, with the goals marked."""

    pairs = _truth_pairs(raw_root, max_pairs)
    cfg = with_root_body_model(cfg, raw_root)
    parts = _SequenceParts(cfg)
    out = {}
    for solver in solvers:
        c = replace(cfg, annotate=replace(cfg.annotate, solver=solver))
        rows = [r for seq, k in pairs if (r := pair_error_terms(seq, k, c, parts(seq))) is not None]
        cat = {key: np.concatenate([r[key] for r in rows]) for key in rows[0]}
        out[solver] = _decomposition_tables(cat)
    return {"pairs": len(pairs), "flow_rule": cfg.annotate.flow, "label_rule": cfg.annotate.labels, "solvers": out}


def _decomposition_tables(cat: dict) -> dict:
    """Summaries of the terms and flows overall, per part and per joint-distance bin."""
    terms = [k for k in cat if k.startswith(("term_", "flow_")) or k == "stored_error"]
    res = {
        "all": {k: _summary(cat[k]) for k in terms},
        "label_wrong_share": float(np.mean(cat["part"] != cat["true_part"])),
        "label_wrong_share_by_rule": {
            rule: float(np.mean(cat[f"part_{rule}"] != cat["true_part"]))
            for rule in LABEL_RULES
            if f"part_{rule}" in cat
        },
    }
    res["per_part"] = {
        sk.PART_NAMES[p]: {k: _summary(cat[k][cat["part"] == p]) for k in terms}
        for p in range(sk.NUM_PARTS)
        if np.any(cat["part"] == p)
    }
    b = JOINT_DISTANCE_BINS_M
    res["per_joint_distance"] = {
        f"{b[i] * 100:.0f}-{b[i + 1] * 100:.0f} cm" if np.isfinite(b[i + 1]) else f">{b[i] * 100:.0f} cm": {
            k: _summary(cat[k][(cat["joint_distance_m"] >= b[i]) & (cat["joint_distance_m"] < b[i + 1])]) for k in terms
        }
        for i in range(len(b) - 1)
    }
    flows = {k[5:]: res["all"][k] for k in terms if k.startswith("flow_")}
    best = min(flows, key=lambda f: flows[f]["median"])
    offset_median = res["all"]["term_offset"]["median"]
    res["best_flow"] = best
    if "bound_mm" in cat:
        res["confidence"] = bound_check(cat)
    res["goals"] = {  # the thresholds are the constants above, not part of the keys
        "median_goal_met": flows[best]["median"] <= MEDIAN_GOAL_TIMES_OFFSET * offset_median,
        "p95_goal_met": flows[best]["p95"] <= (1 - P95_GOAL_CUT) * P95_BEFORE_MM,
    }
    return res


#: Label margins (m) at which the wrong labels are counted.
MARGIN_CHECKS_M = (0.01, 0.02, 0.05)


def bound_check(cat: dict) -> dict:
    """gt_error_bound_m against the synthetic truth: its coverage of the stored flow's
    true error (stored_error) overall and per part, and how the wrong labels (label !=
    true part) fall below the label margins of MARGIN_CHECKS_M, beside all returns."""
    wrong = cat["part"] != cat["true_part"]
    margin = cat["label_margin_m"]
    out = bound_coverage(cat["stored_error"], cat["bound_mm"], cat["part"])
    out["wrong_labels"] = {
        "share_pct": float(np.mean(wrong) * 100),
        "coverage_pct": float(np.mean((cat["stored_error"] <= cat["bound_mm"])[wrong]) * 100) if wrong.any() else None,
        "below_margin_pct": {f"{m * 100:g} cm": float(np.mean(margin[wrong] < m) * 100) for m in MARGIN_CHECKS_M}
        if wrong.any()
        else {},
        "all_below_margin_pct": {f"{m * 100:g} cm": float(np.mean(margin < m) * 100) for m in MARGIN_CHECKS_M},
    }
    return out


def _truth_pairs(raw_root: Path, max_pairs: int) -> list:
    """Up to ``max_pairs`` evenly spaced pairs that have a truth sidecar."""
    root = MmBodyRoot(raw_root)
    pairs = [(s, k) for s in root for k, _ in s.pairs() if s.truth_path(k).is_file()]
    if not pairs:
        raise UserError(f"{raw_root}: no truth sidecar (truth/frame_K.npz); fidelity needs synthetic data")
    step = max(1, len(pairs) // max_pairs)
    return pairs[::step][:max_pairs]


#: The splits doppler-check may fit on; 'train' by default, so that the protocol is
#: never tuned on the test split.
DOPPLER_CHECK_SPLITS = ("train", "test", "all")


def doppler_check(
    path: Path, cfg: PrepareConfig = PrepareConfig(), max_pairs: int = 200, split: str = "train"
) -> DopplerFit:
    """Fit measured velocity against ground-truth radial displacement over body points of
    a raw root or a shard folder, on one split (``train`` by default)."""
    path = Path(path)
    if split not in DOPPLER_CHECK_SPLITS:
        raise UserError(f"--split {split!r}: expected one of {', '.join(DOPPLER_CHECK_SPLITS)}")
    vs, gs = [], []
    if (path / "index.json").is_file():
        ds = ShardDataset(path, None if split == "all" else split)
        if len(ds) and not ds.has_doppler:
            raise UserError(
                f"{path}: these shards carry no Doppler measurement (source "
                f"{ds.attrs().source_format}); there is nothing to check"
            )
        step = max(1, len(ds) // max_pairs)
        for i in range(0, len(ds), step):
            s = ds[i]
            ok = s["flow_valid"]
            vs.append(s["feat1"][ok, 0])
            gs.append(np.einsum("nc,nc->n", s["flow"][ok], radial_directions(s["pc1"][ok])))
    else:
        root = MmBodyRoot(path)
        pairs = [(s, k) for s in root if split in ("all", s.split) for k, _ in s.pairs()]
        step = max(1, len(pairs) // max_pairs)
        cfg = with_root_body_model(cfg, path)
        parts = _SequenceParts(cfg)
        for seq, k in pairs[::step][:max_pairs]:
            rec, *_ = annotate_raw_pair(seq, k, cfg, parts(seq))
            ok = rec["flow_valid"]
            vs.append(rec["velocity"][ok])
            gs.append(np.einsum("nc,nc->n", rec["flow"][ok], radial_directions(rec["points"][ok])))
    if not vs:
        raise UserError(f"{path}: no pairs in split '{split}' to fit the Doppler relation on")
    return fit_doppler(np.concatenate(vs), np.concatenate(gs), cfg.fps, cfg.doppler_sign)


def stats_text(st: dict) -> str:
    """``mmflow stats``'s report of ``shard_stats`` (with the fidelity and its decomposition
    where they were measured), as text lines."""
    lines = []
    lines.append(f"samples per split: {st['samples']}")
    p, m = st["points_per_sample"], st["flow_magnitude_mm"]
    lines.append(
        f"points per sample: min {p.get('min', 0):.0f}, median {p.get('median', 0):.0f}, max {p.get('max', 0):.0f}"
    )
    lines.append(
        f"flow magnitude (mm): mean {m.get('mean', 0):.1f}, median {m.get('median', 0):.1f}, p95 {m.get('p95', 0):.1f}"
    )
    kind = "part" if "points_per_part" in st else "label"
    lines.append(f"points per {kind}: " + ", ".join(f"{k} {v}" for k, v in st[f"points_per_{kind}"].items()))
    if "gt_confidence" in st:
        lines.append(confidence_lines(st))
    for solver, d in st.get("fidelity", {}).get("solvers", {}).items():
        a = d["all"]
        lines.append(
            f"ground-truth error vs true motion, {solver}: mean {a['mean']:.2f} mm, median "
            f"{a['median']:.2f}, p95 {a['p95']:.2f}"
        )
        worst = sorted(((v["mean"], k) for k, v in d.items() if k != "all"), reverse=True)[:3]
        lines.append("    worst parts: " + ", ".join(f"{k} {v:.1f} mm" for v, k in worst))
        dec = st["decomposition"]["solvers"][solver]
        a = dec["all"]
        lines.append(
            "    the paper's rule's causes (mean mm): "
            + ", ".join(f"{t} {a['term_' + t]['mean']:.2f}" for t in ("label", "skin", "offset"))
        )
        lines.append(
            "    wrong labels: "
            + ", ".join(f"{r} {v * 100:.1f} %" for r, v in dec.get("label_wrong_share_by_rule", {}).items())
        )
        rules = [k[len("flow_") :] for k in a if k.startswith("flow_")]
        lines.append(
            "    flow rules (mean / p95 mm): "
            + ", ".join(f"{r} {a['flow_' + r]['mean']:.2f} / {a['flow_' + r]['p95']:.2f}" for r in rules)
        )
    return "\n".join(lines)


def confidence_lines(st: dict) -> str:
    """The ground truth's confidence in ``mmflow stats``: the bound and margin overall, the
    parts with the largest median bound, and the bound's coverage where truth is stored."""
    a = st["gt_confidence"]["all"]
    b, m = a["gt_error_bound_mm"], a["label_margin_mm"]
    worst = sorted(
        ((v["gt_error_bound_mm"]["median"], k) for k, v in st["gt_confidence"]["per_part"].items()), reverse=True
    )[:3]
    lines = [
        f"gt_error_bound (mm): median {b['median']:.2f}, p95 {b['p95']:.2f}; label margin (mm): median "
        f"{m['median']:.1f}, p95 {m['p95']:.1f}",
        "    largest median bound: " + ", ".join(f"{k} {v:.2f} mm" for v, k in worst),
    ]
    cov = st.get("gt_error_bound_coverage")
    if cov:
        lines.append(
            f"    bound covers the true error (synthetic truth) at {cov['all']['coverage_pct']:.1f} % of "
            f"{cov['all']['returns']} returns"
        )
    return "\n".join(lines)
