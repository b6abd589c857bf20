"""Evaluation of DiFF and the baselines on full, variable-size clouds at batch 1, with
the paper's metrics. Test-time results never use a ground-truth prior unless asked for
by name, and then say so in their name."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mmflow_data.errors import UserError
from mmflow_data.files import atomic_write

from .config import MAX_WINDOW_OFFSET, ORACLE_PRIORS, TrainConfig
from .data import open_split, require_prior, to_batch
from .flow_matching import StartSpec, sample_flow, start_state
from .metrics import aggregate, confidence_masks, pooled_subset_metrics, scene_flow_metrics, table_ii
from .network import DiFF
from .uncertainty import spread, spread_radius, uncertainty_summary


def method_label(name: str, prior: str) -> str:
    """A report name that states an oracle prior when one is used."""
    return f"{name} [{ORACLE_PRIORS[prior]}]" if prior in ORACLE_PRIORS else name


class DiFFPredictor:
    """DiFF behind the baselines' interface: ``predict(sample) -> (N, 3)`` metres. With
    ``samples`` K > 1, K flows from K noisy starts S_0 = prior + N(0, sigma^2 I): the
    prediction is their mean, and ``predict_spread`` also gives their per-axis spread."""

    def __init__(
        self,
        model: DiFF,
        cfg: TrainConfig,
        prior: str | None = None,
        steps: int | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
        samples: int = 1,
        spread_scale: float = 1.0,
    ):
        self.model, self.cfg = model.eval(), cfg
        self.spread_scale = spread_scale  # the spread reported is the samples' standard deviation times this
        self.prior = prior or cfg.eval_prior
        self.steps = steps or cfg.steps
        self.samples = samples
        self.device = torch.device(device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.name = method_label("DiFF" if samples == 1 else f"DiFF, mean of {samples} samples", self.prior)

    @torch.no_grad()
    def predict(self, sample: dict) -> np.ndarray:
        if self.samples > 1:
            return self.predict_spread(sample)[0]
        b = to_batch(sample, self.device)
        spec = StartSpec.of(self.cfg, self.prior)
        s0 = start_state(spec, b.prior_doppler, b.prior_radial, self.generator, noise=False, xyz=b.pc1)
        flow = sample_flow(self.model, b, s0, self.steps)
        return flow[0].double().cpu().numpy()

    @torch.no_grad()
    def predict_spread(self, sample: dict) -> tuple[np.ndarray, np.ndarray]:
        """The mean (N, 3) and per-axis standard deviation (N, 3) in metres of ``samples``
        flows, each from its own noisy start (the encoder runs once for all of them)."""
        b = to_batch(sample, self.device)
        K = self.samples
        xyz = b.pc1.expand(K, -1, -1)
        s0 = start_state(
            StartSpec.of(self.cfg, self.prior),
            b.prior_doppler.expand(K, -1, -1),
            b.prior_radial.expand(K, -1, -1),
            self.generator,
            noise=True,
            xyz=xyz,
        )
        flows = sample_flow(self.model, b, s0, self.steps)
        mean, std, _ = spread(flows.double().cpu().numpy())
        return mean, std


#: The most points of one cloud that evaluation predicts on: beyond it a cloud is
#: subsampled (``subsample_cloud``), since kNN and attention grow quadratically (a 98,704-
#: point frame took 48 s per prediction); mmBody's body crops hold a few hundred.
MAX_EVAL_POINTS = 8192
#: The per-point fields of a sample that follow pc1's rows, and those that follow pc2's.
PC1_FIELDS = (
    "pc1",
    "feat1",
    "flow",
    "flow_valid",
    "prior_radial",
    "prior_doppler",
    "part",
    "part_coarse",
    "raw_index",
    "flow_mesh",
    "flow_true",
    "label_margin_m",
    "gt_error_bound_m",
)
PC2_FIELDS = ("pc2", "feat2", "raw_index2")


def cloud_rows(n: int, k: int, cloud: int, max_points: int = MAX_EVAL_POINTS) -> np.ndarray:
    """The rows (n,) or (max_points,) of a cloud of ``n`` points that evaluation predicts
    on: all of them, or ``max_points`` drawn without replacement by
    ``numpy.random.default_rng([K, cloud])`` (cloud 0: frame K, 1: frame K + 1), in order."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng([k, cloud]).choice(n, max_points, replace=False))


def subsample_cloud(sample: dict, max_points: int = MAX_EVAL_POINTS) -> tuple[dict, bool]:
    """The sample with each cloud cut to ``max_points`` rows when it has more: rows drawn
    without replacement by ``numpy.random.default_rng([K, cloud])``, kept in their order
    (the same rows for every method); and whether anything was cut."""
    out, cut = dict(sample), False
    for cloud, names in ((0, PC1_FIELDS), (1, PC2_FIELDS)):
        n = len(sample[names[0]])
        if n <= max_points:
            continue
        rows = cloud_rows(n, int(sample["k"]), cloud, max_points)
        out.update({f: np.asarray(sample[f])[rows] for f in names if f in sample})
        cut = True
    if "window" in sample:
        out["window"] = {}
        for o, fr in sample["window"].items():
            n = len(fr["points"])
            if n > max_points:  # a frame's window rows are the same for every pair that sees it
                rows = np.sort(
                    np.random.default_rng([int(sample["k"]) + o + MAX_WINDOW_OFFSET, 2]).choice(
                        n, max_points, replace=False
                    )
                )
                fr, cut = {f: np.asarray(v)[rows] for f, v in fr.items()}, True
            out["window"][o] = fr
    return out, cut


def check_sample(s: dict) -> None:
    """UserError naming the pair when a cloud, feature or valid flow row is not finite."""
    ok = np.asarray(s["flow_valid"], bool)
    for name, values in (
        ("pc1", s["pc1"]),
        ("pc2", s["pc2"]),
        ("feat1", s["feat1"]),
        ("feat2", s["feat2"]),
        ("flow", np.asarray(s["flow"])[ok]),
    ):
        if not np.isfinite(values).all():
            raise UserError(
                f"{s['sequence']} pair ({s['k']}, {s['k'] + 1}): {name} holds NaN or inf; re-run "
                "'mmflow prepare' on its raw data"
            )


def evaluate(
    predictors: dict,
    shards,
    split: str = "test",
    progress: bool = True,
    max_samples: int | None = None,
    warmup: int = 2,
    spread: bool = False,
    gt_confidence: bool = False,
) -> dict:
    """Per-sample metrics and timings of each predictor on ``split``; the aggregate of each,
    with the 95th and 99th percentiles of the per-point error. The first ``warmup``
    samples are predicted once untimed. ``max_samples`` takes the first samples, or with
    ``spread`` samples evenly spaced over the split. ``gt_confidence``: the aggregate also
    holds the metrics on the subsets of ``metrics.confidence_masks``, pooled over returns."""

    samples, subsampled = eval_samples(predictors, shards, split, max_samples, spread)
    masks = [confidence_masks(s) for s in samples] if gt_confidence else None
    if masks is not None and any(m is None for m in masks):
        raise UserError(
            f"{shards}: --gt-confidence needs gt_error_bound_m and label_margin_m in the shards (schema "
            "4, rigid flow rule); re-run 'mmflow prepare'"
        )
    return {
        name: score_predictor(name, pred, samples, masks, subsampled, warmup, progress)
        for name, pred in predictors.items()
    }


def eval_samples(predictors: dict, shards, split: str, max_samples: int | None, spread: bool) -> tuple[list, int]:
    """The samples ``evaluate`` scores (each cloud cut to MAX_EVAL_POINTS, with the
    windows the predictors read), and how many pairs were cut."""
    offsets = sorted(set().union(*(getattr(p, "window_offsets", ()) for p in predictors.values())))
    ds = open_split(shards, split, window_offsets=tuple(offsets))
    for pred in predictors.values():
        if getattr(pred, "prior", None):
            require_prior(ds, pred.prior)
    n = len(ds) if max_samples is None else min(len(ds), max_samples)
    picks = np.linspace(0, len(ds) - 1, n).round().astype(int) if spread and n < len(ds) else range(n)
    samples, subsampled = [], 0
    for i in picks:
        s, cut = subsample_cloud(ds[int(i)])
        check_sample(s)
        samples.append(s)
        subsampled += cut
    if not any(np.asarray(s["flow_valid"], bool).any() for s in samples):
        raise UserError(f"{shards}: no pair of the {split} split has valid ground-truth flow to score")
    return samples, subsampled


def score_predictor(
    name: str, pred, samples: list, masks: list | None, subsampled: int, warmup: int, progress: bool
) -> dict:
    """One predictor's per-sample metrics and aggregate over ``samples`` (see ``evaluate``;
    ``masks``: each sample's confidence subsets, or None)."""
    dev = str(getattr(pred, "device", "cpu"))
    for s in samples[:warmup]:
        pred.predict(s)
    with_spread = getattr(pred, "samples", 1) > 1
    per, times, point_errors, radii, truths = [], [], [], [], []
    subsets: dict[str, list] = {}
    for i, s in enumerate(tqdm(samples, desc=f"eval {name}", disable=not progress, leave=False)):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        flow, std = pred.predict_spread(s) if with_spread else (pred.predict(s), None)
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1000.0)
        ok = np.asarray(s["flow_valid"], bool)
        if not ok.any():
            continue
        m = scene_flow_metrics(flow[ok], s["flow"][ok])
        m.update(sequence=s["sequence"], k=int(s["k"]))
        per.append(m)
        point_errors.append(np.linalg.norm(flow[ok] - s["flow"][ok], axis=1) * 1000.0)
        if with_spread:
            radii.append(spread_radius(std[ok]))
            truths.append(np.asarray(s["flow"], np.float64)[ok])
        for sub, mask in (masks[i] if masks is not None else {}).items():
            subsets.setdefault(sub, []).append((flow[ok & mask], s["flow"][ok & mask]))
    agg = aggregate(per, times, dev)
    e = np.concatenate(point_errors)
    agg.update(
        point_epe_p95_mm=float(np.percentile(e, 95)),
        point_epe_p99_mm=float(np.percentile(e, 99)),
        pairs_subsampled=subsampled,
        max_points=MAX_EVAL_POINTS,
    )
    if masks is not None:
        agg["gt_confidence"] = pooled_subset_metrics(subsets, sum(len(x) for x in point_errors))
    if with_spread:
        agg["uncertainty"] = uncertainty_summary(
            e / 1000.0, np.concatenate(radii), np.concatenate(truths), getattr(pred, "spread_scale", 1.0)
        )
    return {"per_sample": per, "aggregate": agg}


def write_report(results: dict, out_dir, title: str = "") -> tuple[Path, Path]:
    """metrics.json (every number) and table.md (Table II layout)."""
    out_dir = Path(out_dir)
    mpath = atomic_write(out_dir / "metrics.json", {"torch": torch.__version__, "methods": results})
    tpath = atomic_write(out_dir / "table.md", table_ii({k: v["aggregate"] for k, v in results.items()}, title) + "\n")
    return mpath, tpath
