"""The report's plots: what a reader compares at a glance is drawn on one scale."""
import numpy as np

from pipelines import report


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
