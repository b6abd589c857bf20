"""Baselines behind one predict interface: ``predict(sample) -> flow (N, 3)`` in metres,
where ``sample`` is a shard sample dict. Evaluated by the same metrics code as DiFF."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from diff_model.config import ANNOTATED_FLOW, ORACLE_LABELS, PART_MEAN_FLOW, PART_MEAN_TRACK, ModelConfig, protocol
from diff_model.model.rigid import TwistPrior, twist_start
from diff_model.model.track import part_centroids, ragged_part_velocities, tangential, track_start
from diff_model.predict.predictors import temporal_name
from diff_model.predict.rows import Row
from mmflow_data.arbe import FRAME_RATE_HZ


class ZeroFlow:
    name = "zero"
    row = Row("zero")

    def predict(self, sample: dict) -> np.ndarray:
        return np.zeros_like(sample["pc1"], dtype=np.float64)


class DopplerPrior:
    """The measured Doppler prior alone (alpha * sigma * v / C along the line of sight)."""

    name = "doppler"
    row = Row("doppler")

    def predict(self, sample: dict) -> np.ndarray:
        return np.asarray(sample["prior_doppler"], np.float64)


class NearestTarget:
    """Flow to the nearest point of the target cloud."""

    name = "nearest"
    row = Row("nearest")

    def predict(self, sample: dict) -> np.ndarray:

        p, q = np.asarray(sample["pc1"], np.float64), np.asarray(sample["pc2"], np.float64)
        _, idx = cKDTree(q).query(p)
        return q[idx] - p


UNTRAINED = {"zero": ZeroFlow, "doppler": DopplerPrior, "nearest": NearestTarget}


class PartMeanFlow:
    """Each return given the mean annotated flow of its annotated part in frame K: the
    best any per-part translation can do against the annotation, an oracle that reads
    the ground truth at test time (named so). What it misses is what a translation
    cannot express: each part's rotation and its non-rigid motion. A part without a
    valid flow gets zero."""

    name = PART_MEAN_FLOW
    row = Row("part-mean-flow", oracle="labels+flow")

    def predict(self, sample: dict) -> np.ndarray:
        flow = np.asarray(sample["flow"], np.float64)
        part = np.asarray(sample["part"], np.int64)
        valid = np.asarray(sample["flow_valid"], bool)
        sums = np.zeros((int(part.max(initial=-1)) + 1, 3))
        np.add.at(sums, part[valid], flow[valid])
        counts = np.bincount(part[valid], minlength=len(sums))[:, None]
        return np.divide(sums, counts, out=np.zeros_like(sums), where=counts > 0)[part]


class AnnotatedFlow:
    """The annotated flow itself, an oracle named so: zero error against the annotation,
    and against the synthetic truth the annotation's own error on the same returns."""

    name = ANNOTATED_FLOW
    row = Row("annotated-flow", oracle="flow")

    def predict(self, sample: dict) -> np.ndarray:
        return np.asarray(sample["flow"], np.float64)


class PartMeanTrack:
    """The part track's start with a perfect per-part translation: the measured Doppler
    prior plus the tangential share of each return's part mean annotated flow
    (``PartMeanFlow``), an oracle named so. Between it and the part track lies the
    track's own tangential translation error."""

    name = PART_MEAN_TRACK
    row = Row("part-mean-track", oracle="labels+flow")

    def predict(self, sample: dict) -> np.ndarray:
        mean = torch.as_tensor(PartMeanFlow().predict(sample))[None]
        xyz = torch.as_tensor(np.asarray(sample["pc1"], np.float64))[None]
        return np.asarray(sample["prior_doppler"], np.float64) + tangential(mean, xyz)[0].numpy()


#: Untrained rows that read the ground truth at test time: scored apart, in the oracle table.
ORACLE_BASELINES = {"annotated flow": AnnotatedFlow, "part mean flow": PartMeanFlow, "part mean track": PartMeanTrack}


class PartTrack:
    """The hand-built part track, no learning: per point the measured Doppler prior plus
    the tangential share of its part's velocity, the slope of the part centroid fitted
    over the window (``diff_model.model.track``), with the shards' own part labels in every
    frame (an oracle at test time, named so). Frames missing from the window drop out
    of the fit; a part seen in fewer than two frames adds nothing. With ``twist`` (a
    ``TwistPrior``), each part's rotation too: its twist fitted to frame K's Doppler with
    the track's velocity as the prior (``diff_model.model.rigid``), the 'rigid part track'."""

    def __init__(
        self,
        offsets: tuple[int, ...],
        parts: int,
        gain: float = 1.0,
        fps_hz: float = FRAME_RATE_HZ,
        twist: TwistPrior | None = None,
    ):
        """``fps_hz``: the data's frame rate, for a centred window's latency in its name."""
        self.window_offsets = tuple(sorted(offsets))
        self.parts, self.gain, self.twist = parts, gain, twist
        base = "part track" if twist is None else "rigid part track"
        window_cfg = ModelConfig(window_offsets=self.window_offsets)
        self.name = f"{temporal_name(window_cfg, base, fps_hz)} {ORACLE_LABELS}"
        self.row = Row(
            base.replace(" ", "-"),
            protocol=protocol(window_cfg),
            window_frames=len(self.window_offsets) + 1,
            oracle="labels",
        )

    def predict(self, sample: dict) -> np.ndarray:

        window = sample["window"]
        frames = [(0, sample["pc1"], sample["part"])] + [
            (o, window[o]["points"], window[o]["part"]) for o in self.window_offsets if o in window
        ]
        eye = np.eye(self.parts)
        xyz = [torch.as_tensor(np.asarray(x, np.float64))[None] for _, x, _ in frames]
        weights = [torch.as_tensor(eye[np.asarray(p, np.int64)])[None] for _, _, p in frames]
        offsets = torch.tensor([o for o, _, _ in frames], dtype=torch.float64)
        v = ragged_part_velocities(offsets, xyz, weights, torch.ones(1, len(frames), dtype=torch.bool))
        prior = torch.as_tensor(np.asarray(sample["prior_doppler"], np.float64))[None]
        if self.twist is None:
            return track_start(prior, xyz[0], weights[0], v, self.gain)[0].numpy()
        one = torch.ones(1, 1, dtype=torch.bool, device=xyz[0].device)
        centroids, _ = part_centroids(xyz[0].unsqueeze(1), weights[0].unsqueeze(1), one)
        return twist_start(prior, xyz[0], weights[0], centroids[:, 0], v, self.gain, self.twist)[0].numpy()
