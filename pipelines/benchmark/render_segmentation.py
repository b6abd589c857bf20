"""The benchmark's part-label section: how well each temporal DiFF's segmentation head
labels the test points (overall, per part), where its wrong labels go (the annotated
part's kinematic neighbour, its left-right mirror, or elsewhere) and the confusion
matrix as a figure.

Rendered from the ``segmentation`` entry of results.json alone
(``diff_model.evaluation.metrics.segmentation_accuracy`` per model)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from diff_model.evaluation.metrics import top_confusions
from mmflow_data.markdown import table
from mmflow_data.plotting import pyplot, save_figure

#: The share of test points the head must label with their annotated part (%), held to
#: beside ``render_temporal.TEMPORAL_TARGETS``: a third of the wrong labels of the heads
#: trained with the hand-built track gone.
SEG_TARGET_PCT = 92.0


#: Wrong labels listed per model: the rest are in results.json's confusion matrix.
TOP_CONFUSIONS = 6


def segmentation_rows(segmentation: dict, figure: Path | None = None) -> list[str]:
    """Per model: its accuracy against SEG_TARGET_PCT, every part's recall (weakest
    first), how the errors split and the most frequent wrong labels; then the figure."""
    if not segmentation:
        return []
    md = ["### Part labels", ""]
    rows = []
    for name, seg in segmentation.items():
        met = "met" if seg["accuracy"] >= SEG_TARGET_PCT else "**not met**"
        split = seg.get("error_split")
        rows.append(
            [
                name,
                f"{seg['accuracy']:.1f} ({seg['points']} points)",
                f"≥ {SEG_TARGET_PCT:.0f} %: {met}",
                f"{split['neighbour']:.0f} / {split['mirror']:.0f} / {split['elsewhere']:.0f}" if split else "–",
            ]
        )
    header = [
        "Segmentation head of",
        "labelled right (%)",
        "target",
        "wrong labels: neighbour / mirror / elsewhere (%)",
    ]
    md += table(header, rows) + [""]
    md.append(
        "A *neighbour* is the annotated part's parent or child in the kinematic tree, the *mirror* its left-right "
        "twin. Recall per part (its test points), weakest first:"
    )
    md.append("")
    for name, seg in segmentation.items():
        parts = sorted(seg["per_part"].items(), key=lambda kv: kv[1]["recall"])
        md.append(f"- {name}: " + ", ".join(f"{k} {v['recall']:.0f} % ({v['points']})" for k, v in parts) + ".")
        if seg.get("confusion"):
            top = top_confusions(seg, TOP_CONFUSIONS)
            md.append("  Most frequent wrong labels: " + ", ".join(f"{a} → {b} {p:.0f} %" for a, b, p in top) + ".")
    md.append("")
    if figure is not None:
        md += [f"![part confusion]({figure.name})", ""]
    return md


def confusion_plot(segmentation: dict, out_png: Path) -> Path | None:
    """Each model's confusion matrix, rows normalised to the annotated part's points (%)
    so a part's recall is its diagonal cell; None when no model kept a matrix."""
    kept = {n: s for n, s in segmentation.items() if s.get("confusion")}
    if not kept:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(kept), figsize=(5.6 * len(kept), 5.2), squeeze=False)
    for ax, (name, seg) in zip(axes[0], kept.items()):
        c = np.asarray(seg["confusion"], np.float64)
        share = c / np.maximum(c.sum(axis=1, keepdims=True), 1.0) * 100.0
        image = ax.imshow(share, cmap="viridis", vmin=0.0, vmax=100.0)
        ticks = np.arange(len(seg["names"]))
        ax.set_xticks(ticks, seg["names"], rotation=90, fontsize=6)
        ax.set_yticks(ticks, seg["names"], fontsize=6)
        ax.set_xlabel("predicted part")
        ax.set_ylabel("annotated part")
        ax.set_title(f"{name}: {seg['accuracy']:.1f} % right", fontsize=9)
        fig.colorbar(image, ax=ax, fraction=0.046, label="share of the annotated part's points (%)")
    return save_figure(fig, out_png, 110)
