"""The DiFF network as ``nn.Module``s: the cost volume, the decoder and the DiFF module
that combines them with the encoder, plus the feature normalisation. Flows are metres
per frame in the radar frame; the path, loss and sampler live in ``flow_matching``."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn as nn

from diff_model.config import ModelConfig, TrainConfig
from diff_model.data.batch import RUN_KEY_STRIDE, PairBatch
from diff_model.flow_matching import StartSpec, TrainingPass, euler, sample_path, start_state
from diff_model.model.encoder import Encoder, kan_layer, neighbour_kan_max
from diff_model.model.kan import linear_silu
from diff_model.model.neighbors import gather, knn

#: Radial speeds of human limbs stay within a few m/s: velocity / this is of order one.
VELOCITY_SCALE_MPS = 2.0
#: Time-embedding frequencies span 1 .. this (t in [0, 1] is stretched by it first).
TIME_EMBEDDING_MAX_PERIOD = 1000.0


#: Target points interpolate the flow from this many nearest warped source points in the
#: backward warp (the paper's PC-Warp uses 3).
WARP_NEIGHBOURS = 3


def backward_warp(xyz1: torch.Tensor, flow: torch.Tensor, xyz2: torch.Tensor, k: int = WARP_NEIGHBOURS) -> torch.Tensor:
    """The target moved back by the flow (B, M, 3): at each target point q, the flow
    interpolated by inverse distance from its k nearest warped source points p + s,
    q - sum_i w_i s_i with w_i = (1 / d_i) / sum_j (1 / d_j)."""
    warped = xyz1 + flow
    idx = knn(xyz2, warped, k)  # (B, M, k) into the source
    d = (gather(warped, idx) - xyz2.unsqueeze(2)).norm(dim=-1)  # (B, M, k)
    w = 1.0 / d.clamp(min=1e-8)
    w = w / w.sum(dim=-1, keepdim=True)
    return xyz2 - (w.unsqueeze(-1) * gather(flow, idx)).sum(dim=2)


class CostVolume(nn.Module):
    """For each source point, k neighbours in the target and a KAN aggregator on [source
    feature, neighbour feature, neighbour xyz - source xyz], max-pooled (no norm, no ReLU
    after) -> (B, N, cost_width). Warp 'forward': the source moved by S, neighbours in the
    target; 'backward': the target moved back by S (``backward_warp``), neighbours around
    the unmoved source."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.k = cfg.k_cost
        self.warp = cfg.warp
        self.aggregate = kan_layer(cfg, 2 * cfg.width + 3, cfg.cost_width)

    def forward(self, xyz1, f1, xyz2, f2, flow):
        if self.warp == "backward":
            back = backward_warp(xyz1, flow, xyz2)
            idx = knn(xyz1, back, self.k)
            return neighbour_kan_max(self.aggregate, f1, xyz1, f2, back, idx)
        warped = xyz1 + flow
        idx = knn(warped, xyz2, self.k)
        return neighbour_kan_max(self.aggregate, f1, warped, f2, xyz2, idx)


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """t (B,) in [0, 1] -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(TIME_EMBEDDING_MAX_PERIOD) * torch.arange(half, device=t.device, dtype=torch.float32) / half
    )
    ang = t.float()[:, None] * TIME_EMBEDDING_MAX_PERIOD * freqs[None]
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


class Decoder(nn.Module):
    """Time embedding and the current flow, each projected by a small MLP to the width of
    c, summed with c; KAN layers of ``decoder_widths`` and a linear head regress the
    velocity."""

    def __init__(self, cfg: ModelConfig, c_dim: int | None = None):
        """``c_dim``: the condition's width, cost_width + width unless a model widens it."""
        super().__init__()
        c_dim = c_dim or cfg.cost_width + cfg.width
        self.time_dim = cfg.time_dim
        self.time_mlp = nn.Sequential(nn.Linear(cfg.time_dim, c_dim), nn.SiLU(), nn.Linear(c_dim, c_dim))
        self.flow_mlp = nn.Sequential(nn.Linear(3, c_dim), nn.SiLU(), nn.Linear(c_dim, c_dim))
        dims = (c_dim, *cfg.decoder_widths)
        self.layers = nn.Sequential(*(kan_layer(cfg, a, b) for a, b in zip(dims[:-1], dims[1:])))
        self.head = nn.Linear(dims[-1], 3)
        # zero-initialised output: an untrained model leaves the start state where it is,
        # so DiFF begins exactly at its Doppler-informed prior and learns corrections to it
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, c, flow_scaled, t):
        h = c + self.flow_mlp(flow_scaled) + self.time_mlp(sinusoidal_embedding(t, self.time_dim)).unsqueeze(1)
        return self.head(self.layers(h))

    def prepare(self, c) -> "DecoderCache":
        """What stays fixed while only S_t and t change (the Euler sampler). The first KAN
        layer is linear before its LayerNorm, so W1 (c + L2 z + tau) + b1 splits into
        W1 c + b1 + W1 b2 (kept), (W1 L2) z (one folded matrix) and W1 tau (one row)."""
        first = self.layers[0].linear
        last = self.flow_mlp[2]
        return DecoderCache(base=first(c) + first.weight @ last.bias, flow_weight=first.weight @ last.weight)

    def time_term(self, t):
        """W1 tau(t) (B, w1): the time embedding's share of the first layer."""
        return self.time_mlp(sinusoidal_embedding(t, self.time_dim)) @ self.layers[0].linear.weight.T

    def step(self, cache: "DecoderCache", flow_scaled, time_term):
        """forward(c, flow_scaled, t) from ``prepare(c)`` and ``time_term(t)``, equal up to
        rounding."""
        first, rest = self.layers[0], self.layers[1:]
        z = linear_silu(self.flow_mlp[0], flow_scaled)  # flow_mlp[1] is the SiLU
        h = first.activate(nn.functional.linear(z, cache.flow_weight) + (cache.base + time_term.unsqueeze(1)))
        return self.head(rest(h))


@dataclass
class DecoderCache:
    """base (B, N, w1): W1 c + b1 + W1 b2; flow_weight (w1, c_dim): W1 L2; w1 the first
    decoder width."""

    base: torch.Tensor
    flow_weight: torch.Tensor


@dataclass
class Encoded:
    """Cached per-pair quantities. xyz1 (B, N, 3), xyz2 (B, M, 3), f1 (B, N, C), f2 (B, M, C)."""

    xyz1: torch.Tensor
    xyz2: torch.Tensor
    f1: torch.Tensor
    f2: torch.Tensor


class DiFF(nn.Module):
    """v_pred(S_t, t, c) for a pair of clouds of any sizes (PC1 N points, PC2 M points)."""

    def __init__(self, cfg: ModelConfig, n_features: int = 2):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg, n_features)
        self.cost = CostVolume(cfg)
        self.decoder = Decoder(cfg)

    def centres(self, xyz1: torch.Tensor, xyz2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The encoder's centres (B, 1, 3) of PC1 (B, N, 3) and PC2 (B, M, 3) by
        ``ModelConfig.centring``: PC1's mean for both ('source'), or each cloud's own ('frame')."""
        c1 = xyz1.mean(dim=1, keepdim=True)
        return c1, c1 if self.cfg.centring == "source" else xyz2.mean(dim=1, keepdim=True)

    def encode(self, xyz1, xyz2, feat1=None, feat2=None) -> Encoded:
        """Both clouds through the shared encoder, centred as ``centres`` says. Clouds of
        equal size go through as one batch of 2B (the encoder is per cloud, so this is exact)."""
        c1, c2 = self.centres(xyz1, xyz2)
        if (
            xyz1.shape == xyz2.shape
            and (feat1 is None) == (feat2 is None)
            and (feat1 is None or feat1.shape == feat2.shape)
        ):
            both = self.encoder(
                torch.cat([xyz1, xyz2]), None if feat1 is None else torch.cat([feat1, feat2]), torch.cat([c1, c2])
            )
            f1, f2 = both.chunk(2)
            return Encoded(xyz1, xyz2, f1, f2)
        return Encoded(xyz1, xyz2, self.encoder(xyz1, feat1, c1), self.encoder(xyz2, feat2, c2))

    def encode_run(self, xyz1, xyz2, feat1, feat2, keys: torch.Tensor) -> Encoded:
        """``encode`` of a batch of runs of pairs, encoding each frame once: pair b's frame
        K has key keys[b] (B,) and its frame K + 1 keys[b] + 1, frames of equal key are the
        same points (``data.FixedSizePairs`` with runs), and a key's run is key //
        ``RUN_KEY_STRIDE``. One encoding serves every pair that holds the frame, in either
        role; the gradients of its uses add up. Under 'frame' centring each frame is centred
        on its own mean, as ``encode`` centres it, so this is exact. Under 'source' centring
        every frame of a run is centred on the run's one centre (``run_centres``) instead of
        each pair's PC1 mean: an approximation of ``encode`` for training, whose cost in
        accuracy ``pipelines/results/run_batches_check.json`` holds. xyz1, xyz2
        (B, N, 3); feat1, feat2 (B, N, F) or None."""
        B = xyz1.shape[0]
        uniq, inverse = torch.unique(torch.cat([keys, keys + 1]), return_inverse=True)
        rows = torch.arange(2 * B, device=keys.device)
        first = torch.full((len(uniq),), 2 * B, dtype=torch.long, device=keys.device)
        first = first.scatter_reduce(0, inverse, rows, reduce="amin")  # a row holding each frame
        frames = torch.cat([xyz1, xyz2])[first]
        feats = None if feat1 is None else torch.cat([feat1, feat2])[first]
        centre = frames.mean(dim=1, keepdim=True)
        if self.cfg.centring == "source":
            centre = run_centres(centre, uniq // RUN_KEY_STRIDE)
        enc = self.encoder(frames, feats, centre)[inverse]
        return Encoded(xyz1, xyz2, enc[:B], enc[B:])

    def shares_run_frames(self) -> bool:
        """Whether a batch of runs of pairs encodes each frame once (``encode_run``)."""
        return True

    def encode_pair(self, batch: PairBatch) -> Encoded:
        """``encode`` of the batch's frames K and K + 1, with their features as
        ``model_features`` takes them; a batch of runs of pairs (``pair_key``) encodes each
        of its frames once where the model shares them (``encode_run``)."""
        m = self.cfg
        f1, f2 = model_features(batch.feat1, m), model_features(batch.feat2, m)
        if batch.pair_key is not None and batch.pc1.shape == batch.pc2.shape and self.shares_run_frames():
            return self.encode_run(batch.pc1, batch.pc2, f1, f2, batch.pair_key)
        return self.encode(batch.pc1, batch.pc2, f1, f2)

    def condition(self, enc: Encoded, flow: torch.Tensor) -> torch.Tensor:
        """c = [cost volume at the source warped by ``flow``, source features]."""
        return torch.cat([self.cost(enc.xyz1, enc.f1, enc.xyz2, enc.f2, flow), enc.f1], dim=-1)

    def velocity(self, c, flow, t):
        """v_pred (B, N, 3) m per frame under the condition c (B, N, c_dim) at the flow
        state ``flow`` (B, N, 3) and times t (B,)."""
        s = self.cfg.flow_scale_m
        return self.decoder(c, flow / s, t) * s

    def fixed_condition_velocity(
        self, c: torch.Tensor, steps: int, end_time: float = 1.0
    ) -> Callable[[torch.Tensor, float], torch.Tensor]:
        """The Euler sampler's velocity field v(S, t) under the fixed condition c
        (B, N, c_dim), for t on the grid i end_time / steps: the decoder's share of c
        (``Decoder.prepare``) and every step's time term are computed once, here. It
        returns v in units of ``flow_scale_m``, as the decoder learned it
        (``flow_matching.euler`` takes that unit)."""
        cache = self.decoder.prepare(c)
        B, scale, h = c.shape[0], self.cfg.flow_scale_m, end_time / steps
        t = (torch.arange(steps, device=c.device, dtype=torch.float32) * h).repeat_interleave(B)
        time_terms = self.decoder.time_term(t).view(steps, B, -1)  # every step's in one pass

        def velocity(s: torch.Tensor, t_step: float) -> torch.Tensor:
            return self.decoder.step(cache, s / scale, time_terms[round(t_step / h)])

        return velocity

    def velocity_at(
        self, batch: PairBatch, state: torch.Tensor, t: torch.Tensor, cond_flow: torch.Tensor | None = None
    ) -> torch.Tensor:
        """One full pass: v_pred(S_t, t, c) (B, N, 3) m per frame for the flow state S_t =
        ``state`` (B, N, 3) at times t (B,), with c computed at ``cond_flow`` (B, N, 3)
        (default: S_t itself, the dynamic conditioning)."""
        enc = self.encode_pair(batch)
        return self.velocity(self.condition(enc, state if cond_flow is None else cond_flow), state, t)

    def forward(self, batch: PairBatch, cfg: TrainConfig, generator=None) -> TrainingPass:
        """One training pass on a batch of fixed-size pairs: S_0 from ``cfg``'s start
        state, t ~ U[0, 1] per pair, and v_pred at S_t on the rectified path, its condition
        c computed at S_t ('dynamic' conditioning) or at S_0 ('static'). The contract of
        every flow-matching model here (``TemporalDiFF.forward`` too): the loss is
        ``flow_matching.flow_matching_loss`` of what it returns."""
        s0 = start_state(StartSpec.of(cfg), batch.prior_doppler, batch.prior_radial, generator, xyz=batch.pc1)
        path = sample_path(s0, batch.flow, generator)
        dynamic = self.cfg.conditioning == "dynamic"
        return TrainingPass(self.velocity_at(batch, path.s_t, path.t, path.s_t if dynamic else s0), path.target)


def run_centres(frame_means: torch.Tensor, run: torch.Tensor) -> torch.Tensor:
    """Each frame's run centre (F, 1, 3): the mean of the frame means (F, 1, 3) of the
    frames of its run (run (F,) the run of each frame)."""
    ids, which = torch.unique(run, return_inverse=True)
    sums = frame_means.new_zeros(len(ids), 3).index_add_(0, which, frame_means[:, 0])
    counts = torch.bincount(which, minlength=len(ids)).to(frame_means.dtype)
    return (sums / counts[:, None])[which][:, None]


def model_features(feat: torch.Tensor, cfg: ModelConfig) -> torch.Tensor | None:
    """What the encoder takes of the features: normalised, or None without them."""
    return normalise_features(feat, cfg) if cfg.use_features else None


def normalise_features(feat: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """[velocity m/s, power dB (or intensity)] -> roughly unit scale."""
    return torch.stack([feat[..., 0] / VELOCITY_SCALE_MPS, (feat[..., 1] - cfg.power_offset) / cfg.power_scale], dim=-1)


@torch.no_grad()
def sample_flow(
    model: DiFF,
    batch: PairBatch,
    s0: torch.Tensor,
    steps: int = 10,
    c0: torch.Tensor | None = None,
    end_time: float = 1.0,
) -> torch.Tensor:
    """Euler integration of the learned field from S_0 over t = i end_time / steps; the encoder
    features and c_0 are computed once (and the decoder's share of c_0, see
    ``DiFF.fixed_condition_velocity``), while S_t and t evolve. s0 (B, N, 3), or
    (K, N, 3) for K starts of one pair (B = 1). ``c0``: the condition at S_0 when the
    caller has it (temporal DiFF's, from its window: ``TemporalDiFF.condition_window``);
    without it, the pair's own. ``end_time``: where the integration stops (``flow_matching.euler``)."""
    if c0 is None:
        enc = model.encode_pair(batch)
        if s0.shape[0] != batch.size:  # several starts of one pair: one encoding serves them all
            enc = Encoded(
                *(t.expand(s0.shape[0], *t.shape[1:]).contiguous() for t in (enc.xyz1, enc.xyz2, enc.f1, enc.f2))
            )
        c0 = model.condition(enc, s0)
    velocity = model.fixed_condition_velocity(c0, steps, end_time)
    return euler(velocity, s0, steps, model.cfg.flow_scale_m, end_time)
