"""The trained methods behind the baselines' interface, ``predict(sample) -> (N, 3)``
metres on full clouds at batch 1: DiFF (``DiFFPredictor``), temporal DiFF
(``TemporalPredictor``) and FLOT (``FLOTPredictor``), with the report names that state
an oracle prior or a window's future frames."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import torch
from scipy.spatial import cKDTree

from diff_model.config import (
    ODE_END_WORDS,
    ORACLE_LABELS,
    ORACLE_PRIORS,
    ModelConfig,
    TrainConfig,
    latency_frames,
    protocol,
)
from diff_model.data.batch import PairBatch
from diff_model.data.pairs import to_batch
from diff_model.flow_matching import StartSpec, seeded_generator, start_state
from diff_model.model.flot import FLOT
from diff_model.model.network import DiFF, Encoded, model_features, sample_flow
from diff_model.model.temporal import Context, TemporalDiFF
from diff_model.predict.rows import Row
from diff_model.predict.spread import spread
from mmflow_data.arbe import FRAME_RATE_HZ  # states a centred window's latency in ms
from mmflow_data.errors import UserError


@runtime_checkable
class Predictor(Protocol):
    """The one contract of every method, trained or not (DiFF, DiFF-T, FLOT, the baselines
    and the part track): ``name``, the row it is reported under, and ``predict(sample)``,
    the flow (N, 3) in metres per frame of the sample's frame K. A sample is a dict of
    ``ShardDataset``'s arrays at batch 1. Optional attributes that evaluation reads where a
    method has them: ``prior`` (its start's prior, which the shards must hold),
    ``window_offsets`` (the frames K + o its samples must carry) and ``predict_spread``
    (the mean and per-axis spread of several sampled flows). ``row`` says what the row is
    as fields (``diff_model.predict.rows.Row``): its id is the key readers find it by."""

    name: str
    row: Row

    def predict(self, sample: dict) -> np.ndarray: ...


def oracle_field(prior: str, labels: bool = False) -> str:
    """What a row takes from the ground truth at test time (``Row.oracle``): a prior derived
    from the ground truth (its name), the annotation's part labels ('labels'), both, or ''."""
    return "+".join(([prior] if prior in ORACLE_PRIORS else []) + (["labels"] if labels else []))


def method_label(name: str, prior: str, end_time: float = 1.0) -> str:
    """A report name that states an ODE end time below 1 and an oracle prior when one is used."""
    name = name if end_time == 1.0 else f"{name}{ODE_END_WORDS}{end_time:g}"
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
        self.generator = seeded_generator(self.device, seed)
        self.end_time = cfg.ode_end_time
        self.name = method_label(
            "DiFF" if samples == 1 else f"DiFF, mean of {samples} samples", self.prior, self.end_time
        )
        self.row = Row("diff", end_time=self.end_time, samples=samples, oracle=oracle_field(self.prior))

    @torch.no_grad()
    def predict(self, sample: dict) -> np.ndarray:
        if self.samples > 1:
            return self.predict_spread(sample)[0]
        b = to_batch(sample, self.device)
        spec = StartSpec.of(self.cfg, self.prior)
        s0 = start_state(spec, b.prior_doppler, b.prior_radial, self.generator, noise=False, xyz=b.pc1)
        flow = sample_flow(self.model, b, s0, self.steps, end_time=self.end_time)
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
        flows = sample_flow(self.model, b, s0, self.steps, end_time=self.end_time)
        mean, std, _ = spread(flows.double().cpu().numpy())
        return mean, std


def temporal_name(m: ModelConfig, base: str = "DiFF-T", fps_hz: float = FRAME_RATE_HZ) -> str:
    """A method's name with its protocol and window; a centred one says how many future
    frames it waits for, and for how long at the data's frame rate ``fps_hz`` (the Arbe
    radar's 30 frames/s unless the shards say otherwise: milliFlow's clips run at 10)."""
    kind = protocol(m)
    frames = len(m.window_offsets) + 1
    if kind == "centred":
        lag = latency_frames(m)
        return f"{base}, centred {frames} frames (uses {lag} future frames, {lag * 1000 / fps_hz:.0f} ms)"
    return f"{base}, {kind} {frames} frames"


class TemporalPredictor:
    """Temporal DiFF behind the baselines' interface, ``predict(sample) -> (N, 3)``
    metres, on full clouds of any size; the sample carries its window (``evaluate``
    loads ``window_offsets``). ``steps`` 0 returns the track start itself: the part track
    with predicted labels and no flow network. ``oracle_labels``: the track runs on the
    annotation's part labels of every frame instead of the head's (an oracle at test time,
    named so), which says what the predicted labels still cost. ``tag`` follows the window
    in the name (e.g. ', 24 epochs'): two models over one window are named apart."""

    def __init__(
        self,
        model: TemporalDiFF,
        cfg: TrainConfig,
        prior: str | None = None,
        steps: int | None = None,
        device: str | torch.device = "cpu",
        fps_hz: float = FRAME_RATE_HZ,
        oracle_labels: bool = False,
        end_time: float | None = None,
        tag: str = "",
    ):
        self.model, self.cfg = model.eval(), cfg
        self.prior = prior or cfg.eval_prior
        self.steps = cfg.steps if steps is None else steps
        self.device = torch.device(device)
        self.window_offsets = tuple(cfg.model.window_offsets)
        self.oracle_labels = oracle_labels
        self.end_time = cfg.ode_end_time if end_time is None else end_time
        labels = "annotated" if oracle_labels else "predicted"
        base = f"part track with {labels} labels (no flow network)" if self.steps == 0 else "DiFF-T"
        self.name = method_label(
            temporal_name(cfg.model, base, fps_hz) + tag, self.prior, self.end_time if self.steps else 1.0
        )
        if oracle_labels:
            self.name += f" {ORACLE_LABELS}"
        self.row = Row(
            "diff-t",
            protocol=protocol(cfg.model),
            window_frames=len(self.window_offsets) + 1,
            end_time=self.end_time if self.steps else 1.0,
            start_only=self.steps == 0,
            oracle=oracle_field(self.prior, oracle_labels),
        )
        self._encoded: dict[tuple, torch.Tensor] = {}  # (sequence, frame K + o, points) -> features

    def _remember(self, key: tuple, features: torch.Tensor) -> torch.Tensor:
        """Keep a frame's own-centred encoding under (sequence, frame, points); pairs come
        in sequence order, so the cache keeps about two windows' worth."""
        if key not in self._encoded and len(self._encoded) > 3 * len(self.window_offsets) + 4:
            self._encoded.pop(next(iter(self._encoded)))
        self._encoded[key] = features
        return features

    def _context_features(self, sample: dict, o: int, xyz: torch.Tensor, feat) -> torch.Tensor:
        """A context frame's encoding, computed once while the pairs of its window pass by."""
        key = (sample.get("sequence"), int(sample["k"]) + o, xyz.shape[1])
        if key in self._encoded:
            return self._encoded[key]
        return self._remember(key, self.model.encode_context([xyz], [feat])[0])

    def _encode_pair(self, b: PairBatch, sample: dict) -> Encoded:
        """The pair's encoding; frame K, centred on its own mean as a context frame is, is
        taken from an earlier pair's window when it was one, and kept for later ones. Under
        'frame' centring frame K + 1 is too: it is the next pair's frame K."""
        model = self.model
        if not model.context:
            return model.encode_pair(b)
        seq, k, own = sample.get("sequence"), int(sample["k"]), model.cfg.centring == "frame"
        key1, key2 = (seq, k, b.pc1.shape[1]), (seq, k + 1, b.pc2.shape[1])
        if key1 not in self._encoded and not (own and key2 in self._encoded):
            enc = model.encode_pair(b)
            self._remember(key1, enc.f1)
            if own:
                self._remember(key2, enc.f2)
            return enc
        m = self.cfg.model
        f1 = self._encoded.get(key1)
        if f1 is None:
            f1 = self._remember(key1, model.encoder(b.pc1, model_features(b.feat1, m), b.pc1.mean(dim=1, keepdim=True)))
        f2 = self._encoded.get(key2) if own else None
        if f2 is None:
            f2 = model.encoder(b.pc2, model_features(b.feat2, m), model.centres(b.pc1, b.pc2)[1])
            if own:
                self._remember(key2, f2)
        return Encoded(b.pc1, b.pc2, f1, f2)

    def _inputs(self, sample: dict) -> tuple[PairBatch, Encoded, Context | None]:
        m, model = self.cfg.model, self.model
        b = to_batch(sample, self.device)
        enc = self._encode_pair(b, sample)
        if not model.context:
            return b, enc, None
        window = sample.get("window", {})
        xs, feats, valid = [], [], []
        for o in model.context:
            fr = window.get(o)
            valid.append(fr is not None)
            if fr is None:  # masked: frame K's own points and features stand in
                xs.append(b.pc1)
                feats.append(enc.f1)
                continue
            x = torch.as_tensor(np.asarray(fr["points"]), dtype=torch.float32, device=self.device)[None]
            feat = torch.as_tensor(np.asarray(fr["feat"]), dtype=torch.float32, device=self.device)[None]
            f = model_features(feat, m)
            xs.append(x)
            feats.append(self._context_features(sample, o, x, f))
        return b, enc, Context(xs, feats, torch.tensor([valid], device=self.device))

    @torch.no_grad()
    def predict(self, sample: dict) -> np.ndarray:
        b, enc, ctx = self._inputs(sample)
        spec = StartSpec.of(self.cfg, self.prior)
        radial = start_state(spec, b.prior_doppler, b.prior_radial, noise=False, xyz=b.pc1)
        s0 = self.model.track(enc, ctx, radial, self._oracle_weights(sample) if self.oracle_labels else None)
        if self.steps == 0:
            return s0[0].double().cpu().numpy()
        c0 = self.model.condition_window(enc, s0, ctx, track=s0)
        flow = sample_flow(self.model, b, s0, self.steps, c0, self.end_time)
        return flow[0].double().cpu().numpy()

    def _oracle_weights(self, sample: dict) -> list[torch.Tensor]:
        """One-hot part weights (1, N_f, parts) of the annotation's labels of frames K,
        K + 1 and each context frame (a missing one: frame K's, masked in the fit). Frame
        K + 1's labels are those of its window rows: row for row where they are the pair's
        PC2, else matched to PC2's rows by position (evaluation cut the two to different
        rows). Row for row matters: two returns of one cell share a position, and their
        Doppler may give them different parts."""
        window = sample.get("window", {})
        if "part" not in sample or 1 not in window or any("part" not in window[o] for o in window):
            raise UserError(f"{self.name}: the shards hold no part labels for the oracle track")
        pc2, next_points = np.asarray(sample["pc2"]), np.asarray(window[1]["points"])
        same = pc2.shape == next_points.shape and np.array_equal(pc2, next_points)
        rows = np.arange(len(pc2)) if same else cKDTree(next_points).query(pc2)[1]
        labels = [sample["part"], np.asarray(window[1]["part"])[rows]]
        labels += [window.get(o, sample)["part"] for o in self.model.context]
        eye = torch.eye(self.cfg.model.parts, device=self.device)
        return [eye[torch.as_tensor(np.asarray(x, np.int64), device=self.device)][None] for x in labels]

    @torch.no_grad()
    def segment(self, sample: dict) -> np.ndarray:
        """Predicted part labels (N,) of frame K: from the pair's own encoding, or with
        ``model.seg_window`` from the window's frames too (as the track sees them)."""
        if not self.cfg.model.seg_window:
            enc = self.model.encode_pair(to_batch(sample, self.device))
            return self.model.segment(enc.f1)[0].argmax(-1).cpu().numpy()
        _, enc, ctx = self._inputs(sample)
        return self.model.frame_logits(*self.model.window_frames(enc, ctx))[0][0].argmax(-1).cpu().numpy()


class FLOTPredictor:
    """A trained FLOT behind the predict interface."""

    name = "flot"
    row = Row("flot")

    def __init__(self, model: FLOT, device="cpu"):
        self.model, self.device = model.eval(), torch.device(device)

    @torch.no_grad()
    def predict(self, sample: dict) -> np.ndarray:
        p1 = torch.as_tensor(np.asarray(sample["pc1"]), dtype=torch.float32, device=self.device)[None]
        p2 = torch.as_tensor(np.asarray(sample["pc2"]), dtype=torch.float32, device=self.device)[None]
        return self.model(p1, p2)[0].double().cpu().numpy()
