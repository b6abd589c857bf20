"""The report's plots: what a reader compares at a glance is drawn on one scale."""

import numpy as np

from pipelines import report_blocks as report


def test_prediction_error_panels_share_one_colour_scale(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    gt = rng.normal(scale=0.01, size=(40, 3))
    sample = {"pc1": rng.normal(size=(40, 3)), "flow": gt, "sequence": "test/lab1/sequence_0", "k": 3}
    preds = {"DiFF": gt + rng.normal(scale=0.002, size=gt.shape), "doppler": gt + rng.normal(scale=0.02, size=gt.shape)}
    seen = {}
    monkeypatch.setattr(report, "save_figure", lambda fig, png, dpi: seen.setdefault("fig", fig) and png)
    report.prediction_plot(sample, preds, tmp_path / "p.png")
    limits = [ax.collections[0].get_clim() for ax in seen["fig"].axes if ax.collections and "error" in ax.get_title()]
    want = max(np.linalg.norm(f - gt, axis=1).max() * 1000 for f in preds.values())
    assert len(limits) == 2 and limits[0] == limits[1] == (0.0, want)


def test_the_plateau_is_where_every_later_epoch_stops_paying():
    def row(epoch, lo):
        return {"epoch": epoch, "final_gain_mm": {"value": lo + 0.1, "ci95": [lo, lo + 0.2]}}

    dip = [row(1, 0.5), row(2, -0.3), row(3, 0.05), row(4, -0.01), row(5, -0.02), row(6, 0.0)]
    assert report.plateau_epoch(dip) == 4  # epoch 2's dip is followed by a gain beyond the interval
    assert report.plateau_epoch([row(1, 0.5), row(2, 0.2), row(3, 0.0)]) is None
    text = "\n".join(
        report.curve_rows("DiFF", [dict(r, ratio_to_prior={"value": 0.8, "ci95": [0.7, 0.9]}) for r in dip])
    )
    assert "From epoch 4 on, the remaining 2 epoch(s)" in text


def test_the_curve_verdict_tells_flat_worse_and_stopped_while_falling_apart():
    def row(epoch, gain, lo, hi):
        return {"epoch": epoch, "final_gain_mm": {"value": gain, "ci95": [lo, hi]}}

    flat = [row(1, 0.5, 0.3, 0.7), row(2, 0.07, -0.12, 0.27), row(3, 0.0, 0.0, 0.0)]
    assert "holds 0" in report.curve_verdict(flat, {}) and "cosine" not in report.curve_verdict(flat, {})
    assert "falls along a cosine to 0 at epoch 3" in report.curve_verdict(flat, {"epochs": 3})  # its whole schedule
    worse = [row(1, 0.5, 0.3, 0.7), row(2, -1.97, -2.90, -1.24), row(3, 0.0, 0.0, 0.0)]
    verdict = report.curve_verdict(worse, {})
    assert "raised the validation EPE3D by 1.97 [1.24, 2.90] mm" in verdict and "holds 0" not in verdict
    falling = [row(1, 0.19, -0.12, 0.50), row(2, 0.29, 0.09, 0.52), row(3, 0.0, 0.0, 0.0)]
    assert "stopped after" not in report.curve_verdict(falling, {"epochs": 3, "stop_when_flat": 2})
    stopped = report.curve_verdict(falling, {"epochs": 12, "stop_when_flat": 2})
    assert "stopped after epoch 3 of up to 12" in stopped and "epoch 3 against epoch 1" in stopped
    assert "may still pay" in stopped
    falling4 = falling[:2] + [row(3, 0.2, 0.1, 0.3), row(4, 0.0, 0.0, 0.0)]
    windowed = report.curve_verdict(falling4, {"epochs": 12, "stop_when_flat": 2, "flat_window": 2})
    assert "the mean of epochs 3-4 against that of epochs 1-2" in windowed
