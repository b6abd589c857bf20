"""The benchmark report's ground-truth section: the annotation's own error against the
synthetic truth, where it comes from, and how far each return's ground truth can be trusted."""

from __future__ import annotations

from diff_model.evaluation.metrics import confidence_table
from mmflow_data.markdown import table
from mmflow_data.stats import MEDIAN_GOAL_TIMES_OFFSET, P95_BEFORE_MM, P95_GOAL_CUT


def groundtruth_rows(res: dict, aggregates: dict) -> list[str]:
    """The annotation's own error against the synthetic truth, its sources and its confidence."""
    return [
        "## Ground-truth fidelity",
        "",
        f"Error of the annotation itself, |s_i - true displacement| over {res['groundtruth_fidelity']['pairs']} pairs, "
        "measured against the synthetic truth sidecar (real mmBody has no such truth):",
        "",
        *_fidelity_rows(res["groundtruth_fidelity"]),
        "",
        "### Where the error comes from",
        "",
        *decomposition_rows(res["fidelity_decomposition"]),
        "",
        *confidence_rows(res["fidelity_decomposition"], aggregates),
    ]


def _fidelity_rows(fidelity: dict) -> list[str]:
    rows = []
    for solver, d in fidelity["solvers"].items():
        a = d["all"]
        worst = max(((v["mean"], k) for k, v in d.items() if k != "all"))
        rows.append(
            [solver, f"{a['mean']:.2f}", f"{a['median']:.2f}", f"{a['p95']:.2f}", f"{worst[1]} ({worst[0]:.1f})"]
        )
    return table(["solver", "mean (mm)", "median (mm)", "p95 (mm)", "worst part (mean mm)"], rows)


def _stat(v: dict) -> str:
    return f"{v['mean']:.2f} / {v['median']:.2f} / {v['p95']:.2f}" if v.get("n") else "–"


def decomposition_rows(dec: dict) -> list[str]:
    """The fidelity decomposition as Markdown: causes per solver, the three flow rules
    with the goals, the error against distance to the nearest joint, the worst parts."""

    md = [
        "Each return's error splits exactly into (a) *label*: the wrong part's motion, (b) *skin*: the rigid "
        "part transform applied to the true surface point against that point's true motion, (c) *offset*: "
        "(R - I) e, moving the quantised return's offset e from the surface rigidly. Mean / median / p95, mm:",
        "",
    ]
    md += table(
        ["solver", "wrong labels", "(a) label", "(b) skin", "(c) offset", "total (rigid flow)"],
        [
            [solver, f"{d['label_wrong_share'] * 100:.1f} %"]
            + [_stat(d["all"][term]) for term in ("term_label", "term_skin", "term_offset", "term_total")]
            for solver, d in dec["solvers"].items()
        ],
    )
    d = dec["solvers"]["kinematic"]
    a = d["all"]
    goal_med = MEDIAN_GOAL_TIMES_OFFSET * a["term_offset"]["median"]
    goal_p95 = (1 - P95_GOAL_CUT) * P95_BEFORE_MM
    md += [
        "",
        "Flow rules against the truth (kinematic transforms; `prepare --flow rigid|mesh|blend`), mean / median / "
        "p95, mm:",
        "",
    ]
    md += table(
        ["flow", "error"],
        [
            [f"{rule}{' (default, the paper)' if rule == 'rigid' else ''}", _stat(a["flow_" + rule])]
            for rule in ("rigid", "mesh", "blend")
        ],
    )
    g = d["goals"]
    md += [
        "",
        f"Best: **{d['best_flow']}**. Goal: median at most {MEDIAN_GOAL_TIMES_OFFSET}x the offset term's "
        f"({goal_med:.2f} mm): **{'met' if g['median_goal_met'] else 'not met'}** "
        f"({a['flow_' + d['best_flow']]['median']:.2f}). Goal: p95 at most {goal_p95:.2f} mm (30 % below "
        f"{P95_BEFORE_MM} mm): **{'met' if g['p95_goal_met'] else 'not met'}** "
        f"({a['flow_' + d['best_flow']]['p95']:.2f}).",
        "",
    ]
    md += table(
        ["distance to nearest joint", "returns", "rigid median", "mesh median", "blend median", "(c) offset median"],
        [
            [b, v["term_total"].get("n", 0)]
            + [f"{v[k].get('median', 0):.2f}" for k in ("flow_rigid", "flow_mesh", "flow_blend", "term_offset")]
            for b, v in d["per_joint_distance"].items()
        ],
    )
    worst = sorted(d["per_part"].items(), key=lambda kv: -kv[1]["term_total"]["mean"])[:6]
    md += [""]
    terms = ("term_label", "term_skin", "term_offset", "flow_rigid", "flow_mesh")
    md += table(
        ["part (worst by mean)", "(a) label", "(b) skin", "(c) offset", "rigid", "mesh"],
        [[p, *(_stat(v[t]) for t in terms)] for p, v in worst],
    )
    return md


def confidence_rows(dec: dict, aggregates: dict) -> list[str]:
    """How far each return's ground truth can be trusted: the coverage of gt_error_bound_m
    against the synthetic truth (kinematic solver, rigid rule), where the wrong labels lie
    by label margin, and every method on the trusted and the mislabel-prone returns."""

    c = dec["solvers"].get("kinematic", {}).get("confidence")
    if not c:
        return []
    a, w = c["all"], c["wrong_labels"]
    worst = sorted(c["per_part"].items(), key=lambda kv: kv[1]["coverage_pct"])[:4]
    md = [
        "### How far to trust each return's ground truth",
        "",
        "Each return carries `gt_error_bound_m`, a bound on its annotation error (offset (R - I)e bounded by the "
        "radar cell at its range, plus the part's largest mesh residual, plus the rival part's motion where the "
        "label margin is under 2 cm; `mmflow_data/confidence.py`), and `label_margin_m`. Against the synthetic "
        f"truth over {dec['pairs']} pairs, the bound covers the true error at **{a['coverage_pct']:.1f} %** of "
        f"{a['returns']} returns (goal: 95 %); its median is {a['median_bound_mm']:.2f} mm against a median error "
        f"of {a['median_error_mm']:.2f} mm. Least covered parts: "
        + ", ".join(f"{p} {v['coverage_pct']:.1f} %" for p, v in worst)
        + ".",
        "",
        f"{w['share_pct']:.1f} % of the returns carry a wrong part label; the bound covers "
        f"{w['coverage_pct']:.1f} % of them. By label margin:",
        "",
    ]
    md += table(
        ["margin below", "wrong labels", "all returns"],
        [
            [m, f"{w['below_margin_pct'][m]:.1f} %", f"{w['all_below_margin_pct'][m]:.1f} %"]
            for m in w["below_margin_pct"]
        ],
    )
    by_confidence = confidence_table(aggregates)
    if by_confidence:
        md += [
            "",
            "Every method on the test pairs' returns by the ground truth's confidence (`diff-model eval "
            "--gt-confidence`), EPE3D (mm) / Acc3D Strict (%) pooled over returns; the plain metrics above stay "
            "the headline:",
            "",
            by_confidence,
        ]
    return md + [""]
