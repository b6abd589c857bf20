"""The benchmark report's ground-truth section: the annotation's own error against the
synthetic truth, where it comes from, and how far each return's ground truth can be trusted."""

from __future__ import annotations

from diff_model.evaluation.metrics import confidence_table
from mmflow_data.markdown import table
from mmflow_data.stats import MEDIAN_GOAL_TIMES_OFFSET, P95_BEFORE_MM, P95_GOAL_CUT

from .plan import SEED_RUN


def groundtruth_rows(res: dict, aggregates: dict) -> list[str]:
    """The annotation's own error against the synthetic truth, its sources and its confidence."""
    fidelity = res["groundtruth_fidelity"]
    rules = f"flow rule {fidelity['flow_rule']}, labels {fidelity['label_rule']}" if "flow_rule" in fidelity else ""
    return [
        *truth_rows(aggregates),
        "## Ground-truth fidelity",
        "",
        f"Error of the annotation itself ({rules or 'the paper' + chr(39) + 's rigid rule'}), |s_i - true "
        f"displacement| over {fidelity['pairs']} pairs, measured against the synthetic truth sidecar (real mmBody "
        "has no such truth):",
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


#: How the report names each flow rule of the decomposition (``flow_<rule>`` keys).
FLOW_RULE_WORDS = {
    "surface": "surface: the motion of the body surface the return's cell saw",
    "rigid": "rigid, nearest-bone labels (the paper's)",
    "rigid_surface_labels": "rigid, surface labels",
    "mesh": "mesh: the 4 nearest vertices' motion",
    "blend": "blend of mesh and rigid",
}
#: What the bound of each flow rule that has one is made of.
BOUND_WORDS = {
    "rigid": "offset (R - I)e bounded by the radar cell at its range, plus the part's largest mesh residual, plus "
    "the rival part's motion where the label margin is under 2 cm; `mmflow_data/confidence.py`",
    "surface": "a floor plus a multiple of the spread of the surface motions its cell saw, the rigid rule's where "
    "the cell saw none; `mmflow_data/surface.py`",
}
#: The label term of each label rule in the decomposition.
LABEL_TERMS = {"bone": "term_label", "surface": "term_label_surface_labels"}


def decomposition_rows(dec: dict) -> list[str]:
    """The fidelity decomposition as Markdown: causes per solver, every flow and label
    rule against the truth with the goals, the error by distance to the nearest joint and
    the worst parts."""

    md = [
        "Each return's error under the paper's rule splits exactly into (a) *label*: the wrong part's motion, "
        "(b) *skin*: the rigid part transform applied to the true surface point against that point's true "
        "motion, (c) *offset*: (R - I) e, moving the quantised return's offset e from the surface rigidly. "
        "Mean / median / p95, mm:",
        "",
    ]
    md += table(
        ["solver", "wrong labels", "(a) label", "(b) skin", "(c) offset", "total (rigid flow)"],
        [
            [solver, f"{d.get('label_wrong_share_by_rule', {}).get('bone', d['label_wrong_share']) * 100:.1f} %"]
            + [_stat(d["all"][term]) for term in ("term_label", "term_skin", "term_offset", "term_total")]
            for solver, d in dec["solvers"].items()
        ],
    )
    d = dec["solvers"]["kinematic"]
    a = d["all"]
    stored = dec.get("flow_rule", "rigid")
    rules = [k[len("flow_") :] for k in a if k.startswith("flow_")]
    md += ["", "Flow rules against the truth (kinematic transforms; `prepare --flow`), mean / median / p95, mm:", ""]
    md += table(
        ["flow", "error"],
        [[FLOW_RULE_WORDS.get(r, r) + (" **(the shards')**" if r == stored else ""), _stat(a["flow_" + r])]
         for r in rules],
    )  # fmt: skip
    md += ["", *label_rule_rows(d, dec.get("label_rule", "bone")), "", *_goal_rows(d, a)]
    shown = [r for r in ("surface", "rigid", "mesh", "blend") if r in rules]
    md += table(
        ["distance to nearest joint", "returns", *(f"{r} median" for r in shown), "(c) offset median"],
        [
            [b, v["term_total"].get("n", 0)]
            + [f"{v[k].get('median', 0):.2f}" for k in (*(f"flow_{r}" for r in shown), "term_offset")]
            for b, v in d["per_joint_distance"].items()
        ],
    )
    worst = sorted(d["per_part"].items(), key=lambda kv: -kv[1]["term_total"]["mean"])[:6]
    terms = ("term_label", "term_skin", "term_offset", *(f"flow_{r}" for r in shown))
    md += [""] + table(
        ["part (worst by rigid mean)", "(a) label", "(b) skin", "(c) offset", *shown],
        [[p, *(_stat(v[t]) for t in terms)] for p, v in worst],
    )
    return md


def label_rule_rows(d: dict, stored: str) -> list[str]:
    """Each label rule's share of wrong labels against the truth's part and its label
    term (the rigid rule's error from the wrong part's motion), mean / median / p95 mm."""
    shares = d.get("label_wrong_share_by_rule") or {"bone": d["label_wrong_share"]}
    return [
        "Label rules against the true part of the surface point each return came from (`prepare --labels`):",
        "",
        *table(
            ["labels", "wrong labels", "label term (mm)"],
            [
                [rule + (" **(the shards')**" if rule == stored else ""), f"{share * 100:.1f} %"]
                + [_stat(d["all"][LABEL_TERMS[rule]]) if LABEL_TERMS[rule] in d["all"] else "–"]
                for rule, share in shares.items()
            ],
        ),
    ]


def _goal_rows(d: dict, a: dict) -> list[str]:
    g = d["goals"]
    goal_med = MEDIAN_GOAL_TIMES_OFFSET * a["term_offset"]["median"]
    goal_p95 = (1 - P95_GOAL_CUT) * P95_BEFORE_MM
    return [
        f"Best: **{d['best_flow']}**. Goal: median at most {MEDIAN_GOAL_TIMES_OFFSET}x the offset term's "
        f"({goal_med:.2f} mm): **{'met' if g['median_goal_met'] else 'not met'}** "
        f"({a['flow_' + d['best_flow']]['median']:.2f}). Goal: p95 at most {goal_p95:.2f} mm (30 % below "
        f"{P95_BEFORE_MM} mm): **{'met' if g['p95_goal_met'] else 'not met'}** "
        f"({a['flow_' + d['best_flow']]['p95']:.2f}).",
        "",
    ]


def truth_rows(aggregates: dict) -> list[str]:
    """Every row (a second seed's run apart) scored against the annotation and against the
    synthetic truth on the same returns (``diff_model.evaluation.evaluate``: ``vs_truth``);
    nothing without truth."""
    rows = {k: v for k, v in aggregates.items() if "vs_truth" in v and not k.startswith(SEED_RUN)}
    if not rows:
        return []
    return [
        "## Against the true motion",
        "",
        "Every row on the same returns, scored against the annotation (the headline) and against the synthetic "
        "truth, the true displacement of the surface point each return came from (no model or prior sees it):",
        "",
        *table(
            ["row", "EPE3D vs annotation (mm)", "EPE3D vs truth (mm)", "Acc3D Strict vs annotation", "vs truth"],
            [
                [
                    name,
                    f"{m['epe3d_mm']:.2f}",
                    f"{m['vs_truth']['epe3d_mm']:.2f}",
                    f"{m['acc3d_strict']:.2f}",
                    f"{m['vs_truth']['acc3d_strict']:.2f}",
                ]
                for name, m in rows.items()
            ],
        ),  # fmt: skip
        "",
    ]


def confidence_rows(dec: dict, aggregates: dict) -> list[str]:
    """How far each return's ground truth can be trusted: the coverage of gt_error_bound_m
    against the synthetic truth (kinematic solver, the stored rule), where the wrong labels
    lie by label margin, and every method on the trusted and the mislabel-prone returns."""

    c = dec["solvers"].get("kinematic", {}).get("confidence")
    if not c:
        return []
    a, w = c["all"], c["wrong_labels"]
    worst = sorted(c["per_part"].items(), key=lambda kv: kv[1]["coverage_pct"])[:4]
    bound = BOUND_WORDS[dec.get("flow_rule", "rigid")]
    md = [
        "### How far to trust each return's ground truth",
        "",
        f"Each return carries `gt_error_bound_m`, a bound on its annotation error ({bound}), "
        "and `label_margin_m`. Against the synthetic "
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
