"""Temporal DiFF (method 'diff-t'): DiFF that looks at a window of frames around the
pair. Three additions, each off in the defaults, so that the paper's two-frame DiFF is
its special case (``window_offsets`` (1,), ``parts`` 0, ``track_gain`` 0):

- a part-segmentation head on the shared encoder (``parts`` classes), trained with
  cross-entropy on the shards' part labels of frames K and K + 1 (``seg_weight``); at
  test time the labels are predicted, nothing of the annotation is used;
- a part-track start state: S_0 = the radial prior + lambda x the tangential share of the
  velocity of the point's soft part centroid, fitted over the window
  (``diff_model.model.track``); the flow-matching path runs from there;
- a multi-frame cost volume (``multi_frame_cost``): besides the pair's, one cost volume
  per other frame K + o of the window, of the source warped by o S_t against that frame.

Frames of the window other than K and K + 1 (the context) are encoded without
gradients, each centred on its own mean: the encoder learns from the pair's two frames, a
context frame costs one forward pass instead of a forward and a backward pass, and its
encoding does not depend on the pair that asks for it, so that evaluation encodes each
frame once for every pair whose window holds it (``TemporalPredictor``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from diff_model.config import ModelConfig, TrainConfig
from diff_model.data.batch import PairBatch
from diff_model.data.pairs import context_offsets
from diff_model.flow_matching import StartSpec, TrainingPass, sample_path, start_noise, start_state
from diff_model.model.neighbors import gather, knn
from diff_model.model.network import CostVolume, Decoder, DiFF, Encoded, model_features
from diff_model.model.track import (
    part_features,
    part_velocities,
    ragged_part_velocities,
    relative_centroids,
    tangential,
    track_start,
)


@dataclass
class Context:
    """The window's frames besides K and K + 1, at ``TemporalDiFF.context`` offsets:
    xyz[w] (B, N_w, 3) m and features[w] (B, N_w, width) per frame (any sizes), valid
    (B, W) whether the sequence holds the frame (an invalid one adds nothing)."""

    xyz: list[torch.Tensor]
    features: list[torch.Tensor]
    valid: torch.Tensor


def part_start_noise(xyz: torch.Tensor, weights: torch.Tensor, std_m: float, generator=None) -> torch.Tensor:
    """One random translation per part, across each return's line of sight (B, N, 3) m per
    frame: tangential(sum_p w_ip delta_p, x_i), delta_p ~ N(0, std_m^2 I), for xyz (B, N, 3)
    and soft assignments weights (B, N, P). A held-out track errs by a whole part's
    tangential translation; this is that error's shape, for training the flow network."""
    delta = std_m * torch.randn(
        (weights.shape[0], weights.shape[2], 3), generator=generator, device=weights.device, dtype=xyz.dtype
    )
    return tangential(weights.to(xyz.dtype) @ delta, xyz)


#: Nearest returns of each other frame whose features ``window_evidence`` averages: a
#: body part gives a few returns per frame at N = 256, and the body moves a few mm to cm
#: from one frame to the next, so a point's nearest returns elsewhere lie on its own part.
SEG_WINDOW_NEIGHBOURS = 4


def segmentation_head(cfg: ModelConfig) -> nn.Module:
    """Per-point part logits (B, N, parts) from encoder features (B, N, width), or
    (B, N, 2 width) with ``seg_window`` (the point's own and its window's evidence,
    ``window_evidence``): one linear layer (``seg_hidden`` 0), or linear-SiLU-linear
    through ``seg_hidden`` channels, for a head with more capacity."""
    width = cfg.width * (2 if cfg.seg_window else 1)
    if cfg.seg_hidden == 0:
        return nn.Linear(width, cfg.parts)
    return nn.Sequential(nn.Linear(width, cfg.seg_hidden), nn.SiLU(), nn.Linear(cfg.seg_hidden, cfg.parts))


def window_evidence(
    xyz: list[torch.Tensor], features: list[torch.Tensor], valid: torch.Tensor, k: int = SEG_WINDOW_NEIGHBOURS
) -> list[torch.Tensor]:
    """For every frame j of a window, xyz[j] (B, N_j, 3) m with features[j] (B, N_j, C):
    the mean over the window's other valid frames i (``valid`` (B, W)) of the mean
    features of frame i's ``k`` returns nearest each point of frame j -> (B, N_j, C) per
    frame; zero where no other frame is valid. What one frame lacks (a limb seen from
    another angle, a part that moved apart from its neighbour) is in the others."""
    out = []
    for j, (x, f) in enumerate(zip(xyz, features)):
        total = torch.zeros_like(f)
        count = torch.zeros(f.shape[0], 1, 1, dtype=f.dtype, device=f.device)
        for i, (xi, fi) in enumerate(zip(xyz, features)):
            if i == j:
                continue
            w = valid[:, i].to(f.dtype)[:, None, None]
            total = total + gather(fi, knn(x, xi, k)).mean(dim=2) * w
            count = count + w
        out.append(total / count.clamp(min=1.0))
    return out


#: The distance from a part's centroid (m) at which a unit rotation output of the learned
#: track moves a return by one flow scale: about a limb's radius to its ends, so that the
#: head's outputs for translation and rotation start on one scale.
ROTATION_ARM_M = 0.1


class PartVelocityHead(nn.Module):
    """A learned correction of each part's track velocity (``model.track_head`` hidden
    channels) from what the window shows of the part: its mean features in frame K and
    over the other valid frames, its centroid in every frame of the window relative to
    frame K's with its mass (log 1 + returns), and its track velocity; lengths in units of
    ``flow_scale_m``. With ``model.track_rotation`` it also gives each part's rotation
    about its frame-K centroid (rad per frame; a unit output turns a return
    ``ROTATION_ARM_M`` from the centroid by one flow scale). Its last layer starts at zero,
    so an untrained head is the hand-built track."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.scale_m, self.rotation = cfg.flow_scale_m, cfg.track_rotation
        frames = len(cfg.window_offsets) + 1
        self.net = nn.Sequential(
            nn.Linear(2 * cfg.width + 3 + 4 * frames, cfg.track_head),
            nn.SiLU(),
            nn.Linear(cfg.track_head, 6 if cfg.track_rotation else 3),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(
        self,
        velocity: torch.Tensor,
        xyz: list[torch.Tensor],
        features: list[torch.Tensor],
        weights: list[torch.Tensor],
        valid: torch.Tensor,
    ) -> torch.Tensor:
        """velocity (B, P, 3) m per frame; xyz[w] (B, N_w, 3) m, features[w] (B, N_w, width)
        and weights[w] (B, N_w, P) of frame K first, then the window's other frames, as
        ``TemporalDiFF.window_frames`` gives them; valid (B, W) -> the corrected velocity
        (B, P, 3) m per frame, and each part's rotation (B, P, 3) rad per frame, or None
        without ``model.track_rotation``."""
        own = part_features(features[0], weights[0])
        others = torch.zeros_like(own)
        count = torch.zeros(own.shape[0], 1, 1, dtype=own.dtype, device=own.device)
        for w in range(1, len(features)):
            on = valid[:, w].to(own.dtype)[:, None, None]
            others, count = others + part_features(features[w], weights[w]) * on, count + on
        moved, mass = relative_centroids(xyz, weights, valid)
        x = torch.cat(
            [
                own,
                others / count.clamp(min=1.0),
                velocity.to(own.dtype) / self.scale_m,
                (moved / self.scale_m).flatten(2).to(own.dtype),
                torch.log1p(mass).to(own.dtype),
            ],
            dim=-1,
        )
        out = self.net(x) * self.scale_m
        rotation = out[..., 3:] / ROTATION_ARM_M if self.rotation else None
        return velocity + out[..., :3], rotation


class TemporalDiFF(DiFF):
    """v_pred(S_t, t, c) from a window of frames; see the module's docstring."""

    def __init__(self, cfg: ModelConfig, n_features: int = 2):
        super().__init__(cfg, n_features)
        self.context = context_offsets(cfg.window_offsets)
        self.cost_offsets = self.context if cfg.multi_frame_cost else ()
        self.context_costs = nn.ModuleList(CostVolume(cfg) for _ in self.cost_offsets)
        c_dim = cfg.cost_width * (1 + len(self.cost_offsets)) + cfg.width
        if self.cost_offsets:
            self.decoder = Decoder(cfg, c_dim)
        self.segment = segmentation_head(cfg) if cfg.parts else None
        self.part_velocity = PartVelocityHead(cfg) if cfg.track_head else None
        self.track_embedding = (
            nn.Sequential(nn.Linear(3, c_dim), nn.SiLU(), nn.Linear(c_dim, c_dim)) if cfg.track_condition else None
        )

    def shares_run_frames(self) -> bool:
        """Only under 'frame' centring, where it is exact: under 'source' every pair's two
        frames are encoded on its own PC1 mean, since frame K's encoding, centred so, serves
        as its own-centred context frame."""
        return self.cfg.centring == "frame"

    def encode_context(self, xyz: list[torch.Tensor], features: list[torch.Tensor | None]) -> list[torch.Tensor]:
        """Context frames xyz[w] (B, N_w, 3) through the shared encoder, each centred on its
        own mean, without gradients -> (B, N_w, width) each; frames of one size go
        through as one batch."""
        with torch.no_grad():
            if len({x.shape for x in xyz}) == 1:
                W, (B, N, _) = len(xyz), xyz[0].shape
                stacked = torch.cat(xyz)
                both = self.encoder(
                    stacked, None if features[0] is None else torch.cat(features), stacked.mean(dim=1, keepdim=True)
                )
                return list(both.view(W, B, N, -1).unbind(0))
            return [self.encoder(x, f, x.mean(dim=1, keepdim=True)) for x, f in zip(xyz, features)]

    def encode_shared(
        self, xyz: torch.Tensor, features: torch.Tensor, keys: torch.Tensor, known: tuple | None = None
    ) -> list[torch.Tensor]:
        """``encode_context`` of the window frames xyz (B, W, N, 3), features (B, W, N, F),
        encoding once each frame that several pairs share: pairs whose ``keys`` (B, W) are
        equal and not -1 hold the same frame (the same points), so one encoding serves all
        of them. ``known`` (keys (P,), encodings (P, N, width)): frames encoded already,
        the pairs' own (centred on their own mean, as a context frame is), reused
        detached. Returns (B, N, width) per window frame, as ``encode_context`` would."""
        B, W, N, _ = xyz.shape
        flat = keys.reshape(-1).clone()
        lone = flat < 0  # a missing frame: its own entry (it is masked wherever it is used)
        flat[lone] = -1 - torch.arange(int(lone.sum()), device=flat.device)
        uniq, inverse = torch.unique(flat, return_inverse=True)
        first = torch.full((len(uniq),), B * W, dtype=torch.long, device=flat.device)
        first = first.scatter_reduce(0, inverse, torch.arange(B * W, device=flat.device), reduce="amin")
        match = torch.zeros(len(uniq), 1, dtype=torch.bool, device=flat.device)
        if known is not None:
            match = uniq[:, None] == known[0][None, :]  # (U, B): unique frame u is pair b's frame K
        todo = ~match.any(1)
        if todo.any():
            rows = first[todo]
            frames = xyz.reshape(B * W, N, 3)[rows]
            feats = None if features is None else features.reshape(B * W, N, -1)[rows]
            fresh = self.encode_context([frames], [feats])[0]
            enc = fresh.new_empty(len(uniq), N, fresh.shape[-1])
            enc[todo] = fresh
        else:  # every window frame is one of the pairs' own
            enc = known[1].new_empty(len(uniq), N, known[1].shape[-1])
        if known is not None and not todo.all():
            enc[~todo] = known[1].detach()[match[~todo].float().argmax(1)]
        return list(enc[inverse].view(B, W, N, -1).unbind(1))

    def condition_window(
        self, enc: Encoded, flow: torch.Tensor, ctx: Context | None, track: torch.Tensor | None = None
    ) -> torch.Tensor:
        """c = [pair's cost volume, one per ``cost_offsets`` frame (zero where invalid),
        source features] (B, N, c_dim); the cost volume of frame K + o warps the source
        by o x flow. With ``track_condition``, plus the embedding of ``track`` (B, N, 3) m
        per frame, the noise-free track start, in units of ``flow_scale_m``."""
        parts = [self.cost(enc.xyz1, enc.f1, enc.xyz2, enc.f2, flow)]
        for o, cost in zip(self.cost_offsets, self.context_costs):
            w = self.context.index(o)
            valid = ctx.valid[:, w].to(flow.dtype)[:, None, None]
            parts.append(cost(enc.xyz1, enc.f1, ctx.xyz[w], ctx.features[w], o * flow) * valid)
        parts.append(enc.f1)
        c = torch.cat(parts, dim=-1)
        if self.track_embedding is None:
            return c
        return c + self.track_embedding(track / self.cfg.flow_scale_m)

    def frame_logits(self, xyz: list[torch.Tensor], features: list[torch.Tensor], valid: torch.Tensor):
        """Part logits (B, N_j, parts) of every frame j of a window (xyz[j], features[j],
        valid (B, W)): from the frame's own features, and with ``seg_window`` from its
        window's evidence too (``window_evidence``)."""
        if not self.cfg.seg_window:
            return [self.segment(f) for f in features]
        evidence = window_evidence(xyz, features, valid)
        return [self.segment(torch.cat([f, e], dim=-1)) for f, e in zip(features, evidence)]

    def window_frames(self, enc: Encoded, ctx: Context | None):
        """The window as ``frame_logits`` takes it: frames K, K + 1, then each context frame."""
        ones = torch.ones(enc.xyz1.shape[0], 2, dtype=torch.bool, device=enc.xyz1.device)
        if ctx is None:
            return [enc.xyz1, enc.xyz2], [enc.f1, enc.f2], ones
        return [enc.xyz1, enc.xyz2, *ctx.xyz], [enc.f1, enc.f2, *ctx.features], torch.cat([ones, ctx.valid], dim=1)

    def track(
        self, enc: Encoded, ctx: Context | None, radial: torch.Tensor, labels: list[torch.Tensor] | None = None
    ) -> torch.Tensor:
        """The part-track start (B, N, 3) from ``radial``, the radial prior of frame K.
        The part weights are the head's (the softmax of ``frame_logits``, detached: the
        track does not train the head), or ``labels``: given weights (B, N_f, parts) of
        frames K, K + 1 and each context frame, in that order (an oracle's, from the
        annotation, ``TemporalPredictor(oracle_labels=True)``, or the head's already)."""
        if self.cfg.track_gain == 0 or self.segment is None:
            return radial
        xyz, features, valid = self.window_frames(enc, ctx)
        if labels is None:
            labels = [F.softmax(lg, dim=-1).detach() for lg in self.frame_logits(xyz, features, valid)]
        offsets = torch.tensor((0, 1) + self.context, device=radial.device, dtype=radial.dtype)
        if len({x.shape[1] for x in xyz}) == 1:
            v = part_velocities(offsets, torch.stack(xyz, 1), torch.stack(list(labels), 1), valid)
        else:
            v = ragged_part_velocities(offsets, xyz, list(labels), valid)
        rotation = None
        if self.part_velocity is not None:
            v, rotation = self.part_velocity(v, xyz, features, list(labels), valid)
        return track_start(radial, enc.xyz1, labels[0], v, self.cfg.track_gain, rotation)

    def forward(self, batch: PairBatch, cfg: TrainConfig, generator=None) -> TrainingPass:
        """One training pass on a batch of fixed-size windows (``DiFF.forward``'s contract):
        the velocity and its target on the rectified path from the track start, and the
        segmentation logits of frames K and K + 1 with their labels, where there is a head."""
        enc = self.encode_pair(batch)
        ctx = self.training_context(batch, enc) if self.context else None
        spec, apart = StartSpec.of(cfg), self.track_embedding is not None  # apart: the noise after the track
        radial = start_state(spec, batch.prior_doppler, batch.prior_radial, generator, not apart, batch.pc1)
        logits = self.frame_logits(*self.window_frames(enc, ctx)) if self.segment is not None else None
        weights = [F.softmax(lg, dim=-1).detach() for lg in logits] if logits is not None else None
        learned = self.track(enc, ctx, radial, weights)
        s0 = track = learned.detach()  # the flow loss does not train the start; its own loss does
        if apart:
            s0 = track + start_noise(spec, track, generator)
        if cfg.part_noise_m > 0 and weights is not None:
            s0 = s0 + part_start_noise(enc.xyz1, weights[0], cfg.part_noise_m, generator)
        path = sample_path(s0, batch.flow, generator)
        c = self.condition_window(enc, path.s_t if self.cfg.conditioning == "dynamic" else s0, ctx, track)
        out = TrainingPass(self.velocity(c, path.s_t, path.t), path.target)
        if self.part_velocity is not None:
            out = out._replace(start=learned, start_target=batch.flow)
        if logits is not None and batch.has_labels:
            out = out._replace(
                seg_logits=torch.cat(logits[:2], dim=1), seg_labels=torch.cat([batch.part1, batch.part2], dim=1)
            )
        return out

    def training_context(self, batch: PairBatch, own: Encoded | None = None) -> Context:
        """The window's context frames of a training batch, encoded without gradients; a
        batch of one run of pairs (``win_key``) encodes each shared frame once, and takes
        a frame that is one of the pairs' own from ``own``, their encodings: frame K, and
        under 'frame' centring frame K + 1 too (it is then centred on its own mean)."""
        xs = list(batch.win_pc.unbind(1))
        fs = [model_features(f, self.cfg) for f in batch.win_feat.unbind(1)]
        if batch.win_key is not None:
            stacked = None if fs[0] is None else torch.stack(fs, 1)
            known = None
            if batch.pair_key is not None and own is not None:
                known = (batch.pair_key, own.f1)
                if self.cfg.centring == "frame":
                    known = (torch.cat([batch.pair_key, batch.pair_key + 1]), torch.cat([own.f1, own.f2]))
            return Context(xs, self.encode_shared(batch.win_pc, stacked, batch.win_key, known), batch.win_valid)
        return Context(xs, self.encode_context(xs, fs), batch.win_valid)
