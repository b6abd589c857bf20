"""Model and training configurations. Named configs: 'cpu' (learns in minutes on 2
cores), 'paper' (the DiFF paper's mmBody settings), 'milliflow' (the paper's and the
authors' milliFlow settings: N = 128, k = 6 / 4, batch 32, the radial prior derived from
the ground truth, an oracle at test time), 'tiny' (tests); a JSON file may override any
field."""

from __future__ import annotations

import json
import math
import types
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated, Literal, Union, get_args, get_origin, get_type_hints

from mmflow_data.arbe import FRAME_RATE_HZ, VELOCITY_STEP_MPS
from mmflow_data.errors import UserError
from mmflow_data.files import InputError, read_bounded

#: Start-state priors: the measured Doppler prior, the radial projection of the ground
#: truth, that projection with simulated measurement error (quantised to the radar's
#: velocity bin, random sign flips and a scale jitter), or Gaussian noise (the "w/o
#: Doppler prior" ablation).
Prior = Literal["doppler", "radial_gt", "radial_gt_noisy", "gaussian"]
PRIORS = get_args(Prior)
#: Trainable methods (``diff_model.predict.methods.METHODS`` holds their model, loss and predictor).
Method = Literal["diff", "flot", "diff-t"]
METHOD_NAMES = get_args(Method)
#: The temporal model's protocols: 'two-frame' (the pair only), 'causal' (frames up to
#: K + 1: online use) and 'centred' (frames after K + 1 too: offline annotation, latency
#: max(offsets) - 1 frames). A result's name says which (``protocol``).
PROTOCOLS = ("two-frame", "causal", "centred")
#: The farthest frame a window may reach from K: the track is fitted over at most 2 s of
#: a 30 frames/s recording, beyond which a body part's velocity no longer persists.
MAX_WINDOW_OFFSET = 60
#: Layer kinds: KAN (linear, LayerNorm, grouped rational activation) or MLP (linear, LayerNorm, SiLU).
Activation = Literal["kan", "mlp"]
ACTIVATIONS = get_args(Activation)
#: Conditioning: c_t recomputed from S_t at every step (dynamic) or c_0 from S_0 (static).
Conditioning = Literal["dynamic", "static"]
CONDITIONINGS = get_args(Conditioning)
#: Priors derived from the ground truth: a test-time result with one is an oracle result.
ORACLE_PRIORS = {
    "radial_gt": "oracle radial prior (derived from the ground truth)",
    "radial_gt_noisy": "oracle radial prior with simulated noise (derived from the ground truth)",
}
#: The name tag of a result whose part track runs on the annotation's part labels (an oracle).
ORACLE_LABELS = "[oracle: ground-truth part labels]"
#: The name of the row that gives each return its annotated part's mean annotated flow (an oracle).
PART_MEAN_FLOW = "per-part mean annotated flow [oracle: ground-truth part labels and flow]"
#: The row that predicts the annotated flow itself (an oracle): against the synthetic truth,
#: the annotation's own error on the scored returns.
ANNOTATED_FLOW = "the annotated flow itself [oracle: the ground truth]"
#: The row that starts as the part track would with a perfect per-part translation (an oracle).
PART_MEAN_TRACK = (
    "measured Doppler prior + tangential share of the per-part mean annotated flow "
    "[oracle: ground-truth part labels and flow]"
)
#: What a method's name adds when its sampler stops before t = 1 (``ode_end_time``).
ODE_END_WORDS = ", ODE to t = "
#: What the encoder sees of position: xyz centred on PC1's mean (translation-free, the
#: line of sight lost), absolute radar-frame xyz, or centred xyz plus the unit line of
#: sight r_hat (which part of S_t is radial).
InputGeometry = Literal["centred", "absolute", "centred_rhat"]
INPUT_GEOMETRIES = get_args(InputGeometry)
#: Cost-volume warping: the source moved forward by S (neighbours in the target), or the
#: target moved back by S interpolated at each target point from its 3 nearest warped
#: source points (the paper's PC-Warp), neighbours around the unmoved source.
Warp = Literal["forward", "backward"]
WARPS = get_args(Warp)
#: Where the encoder centres each cloud: both on PC1's mean (the paper's pair-centred
#: input), or each frame on its own mean, so that a frame's encoding does not depend on the
#: pair that asks for it and a frame two pairs share (K + 1 of one, K of the next) is encoded
#: once exactly (``run_batches``, ``DiFF.encode_run``). The neighbour blocks see only
#: relative xyz, so the choice moves the input projection of PC2 alone, by PC2's mean minus
#: PC1's. Under 'source', run batches train two-frame DiFF on each run's one centre instead.
Centring = Literal["source", "frame"]
CENTRINGS = get_args(Centring)


#: The largest N a config may sample per cloud: the neighbour blocks and the attention
#: grow with it, and beyond this one step no longer fits a CPU's patience or a GPU's memory
#: (the paper trains at 512; the largest real mmBody crops hold a few thousand returns).
MAX_N_POINTS = 16384
#: The most Euler steps a config or a command may ask for: the paper uses 10, and 1 scores
#: as well; beyond this a run is a mistake.
MAX_STEPS = 1000
#: The widest layer a config may ask for: the paper's widths are 64-192, and a 4096-wide
#: layer already needs gigabytes of activations at N = 512; beyond it a run fails in the
#: allocator instead of training.
MAX_WIDTH = 4096
#: The most encoder blocks or decoder layers: the paper uses 3 and 2; a network 64 deep is
#: beyond any sensible run, and 100000 fails in the allocator after a minute of building.
MAX_DEPTH = 64
#: The highest power of a rational activation's numerator or denominator (the paper: 5
#: over 4): x^16 already overflows float32 for |x| > 250.
MAX_RATIONAL_DEGREE = 16
#: The most part classes a segmentation head may have: SMPL-X has 55 joints, the coarse
#: labelling 22; a thousand is beyond any body model.
MAX_PARTS = 1024
#: The most epochs (and epochs a stopping rule may look back): weeks of a GPU at the paper's scale.
MAX_EPOCHS = 100_000
#: The most data loader processes: beyond any machine's cores.
MAX_WORKERS = 256
#: The largest count of samples or steps a field may name (a 32-bit integer).
MAX_COUNT = 2**31 - 1
#: The largest weight of a term beside the flow loss (its weight is 1), of the prior in
#: the start (alpha) or of the track's tangential velocity: a hundred times is far beyond any
#: sensible run, and larger values overflow the loss to inf.
MAX_WEIGHT = 100.0
#: The power features' offset and scale in dB, (power - offset) / scale: radar powers are
#: tens of dB, so offsets beyond 10^4 dB or scales below 10^-3 dB only make features
#: beyond 10^7, which overflow the network.
MAX_POWER_DB = 1e4
MIN_POWER_SCALE_DB = 1e-3
#: Why the other upper bounds of the config fields' ``Range``s: a mistyped value is named by
#: ``validate`` and not met later as an overflow or an allocator error. The seed must fit
#: numpy's and torch's seeds. lr and weight_decay above 1 zero or blow up AdamW's weights in
#: one step; flows are at most centimetres per frame, so 10 m per frame for flow_scale_m,
#: sigma and gaussian_std_m is far beyond any sensible scale; 256 neighbours, heads or
#: batches of 65536 are beyond any sensible run.


@dataclass(frozen=True)
class Range:
    """A numeric config field's bounds, read by ``validate`` from its type
    (``Annotated[int, Range(1, MAX_WIDTH)]``): at least ``low`` (above it when
    ``low_open``) and at most ``high``; None: unbounded on that side."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False


@dataclass(frozen=True)
class ModelConfig:
    """Widths follow the paper: 64-d encoder features, 128-d cost volume, condition
    c = [cost (128), source features (64)]. flow_scale_m: flows are divided by it inside
    the network (inputs) and multiplied back (outputs).

    ``input_geometry`` is 'centred', the paper's: it scored 5.97 against 6.09 mm for
    'centred_rhat' over 2 seeds at the benchmark's 4096 pairs (seed spreads 0.05 and 0.10).
    Departs from the authors' code: the decoder is 128 -> 64 where theirs is 512 -> 256
    (``decoder_widths``), and the cost volume warps forward (``warp``; 'backward' is the
    paper's PC-Warp); the model study found neither alternative better."""

    width: Annotated[int, Range(1, MAX_WIDTH)] = 64  # encoder feature width
    cost_width: Annotated[int, Range(1, MAX_WIDTH)] = 128  # cost-volume width
    k_encoder: Annotated[int, Range(1, 256)] = 24  # neighbours of each point in the encoder's KAN blocks
    k_cost: Annotated[int, Range(1, 256)] = 16  # target neighbours of each source point in the cost volume
    heads: Annotated[int, Range(1, 256)] = 4  # global-attention heads
    blocks: Annotated[int, Range(0, MAX_DEPTH)] = 3  # KAN blocks of the encoder
    activation: Activation = "kan"  # one of ACTIVATIONS
    conditioning: Conditioning = "dynamic"  # one of CONDITIONINGS
    use_features: bool = True  # append velocity and power to xyz (False: xyz only)
    input_geometry: InputGeometry = "centred"  # one of INPUT_GEOMETRIES (the paper's)
    warp: Warp = "forward"  # one of WARPS
    centring: Centring = "source"  # one of CENTRINGS (the paper's: both clouds on PC1's mean)
    decoder_widths: tuple[int, ...] = (128, 64)  # hidden KAN widths of the decoder, c_dim -> ... -> head
    rational_groups: Annotated[int, Range(1, MAX_WIDTH)] = 8
    rational_m: Annotated[int, Range(0, MAX_RATIONAL_DEGREE)] = 5
    rational_n: Annotated[int, Range(1, MAX_RATIONAL_DEGREE)] = 4
    time_dim: Annotated[int, Range(2, MAX_WIDTH)] = 64
    flow_scale_m: Annotated[float, Range(0.0, 10.0, low_open=True)] = 0.05
    # features: (power - offset) / scale; intensity for milliFlow
    power_offset: Annotated[float, Range(-MAX_POWER_DB, MAX_POWER_DB)] = 110.0
    power_scale: Annotated[float, Range(MIN_POWER_SCALE_DB, MAX_POWER_DB)] = 15.0
    # Temporal DiFF (method 'diff-t', ``diff_model.model.temporal``); these defaults are the paper's two-frame DiFF.
    window_offsets: tuple[int, ...] = (1,)  # frames K + o seen besides K; holds 1 (the pair's target), never 0
    parts: Annotated[int, Range(0, MAX_PARTS)] = 0  # classes of the part-segmentation head on the encoder (0: no head)
    # the head's hidden width: 0 one linear layer, else linear-SiLU-linear
    seg_hidden: Annotated[int, Range(0, MAX_WIDTH)] = 0
    # the head also sees each point's window: the other frames' features at its nearest returns, averaged
    seg_window: bool = False
    track_gain: Annotated[float, Range(0.0, MAX_WEIGHT)] = (
        0.0  # lambda: S_0 += lambda * tangential velocity of the point's part track
    )
    multi_frame_cost: bool = False  # a cost volume against every frame of the window, not only K + 1
    # hidden width of a learned correction of each part's track velocity, from the part's pooled features in frame
    # K and over the window (``model.track.part_features``; 0: none, the hand-built track), trained by the start's
    # own loss (``TrainConfig.track_weight``)
    track_head: Annotated[int, Range(0, MAX_WIDTH)] = 0
    # that head also regresses each part's rotation omega (rad per frame) about its frame-K centroid c_p, so a
    # point's track velocity is sum_p w_ip (v_p + omega_p x (x_i - c_p)): the annotation moves each part rigidly
    track_rotation: bool = False
    # the noise-free track start, embedded and added to the condition c: the network knows the track apart from the
    # start noise it removes. Off by measurement (pipelines/results/archive/temporal_study_start)
    track_condition: bool = False


@dataclass(frozen=True)
class TrainConfig:
    """prior: the training start state. The default, 'radial_gt_noisy', is the radial
    projection of the ground truth with simulated measurement error (quantised to the
    velocity bin, sign flips, scale jitter); it departs from the paper's text ('radial_gt')
    and from the authors' code (the measured Doppler, 'doppler'): in the model study it beat
    'radial_gt' by more than the seed spread, and 'doppler' did not. alpha, sigma:
    S_0 = alpha * prior + N(0, sigma^2); eval_prior is the honest test-time default (the
    measured Doppler prior)."""

    name: str = "cpu"
    method: Method = "diff"  # one of METHOD_NAMES (FLOT, the baseline, through the same trainer)
    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: Annotated[int, Range(1, MAX_EPOCHS)] = 12
    batch_size: Annotated[int, Range(1, 65536)] = 8
    lr: Annotated[float, Range(0.0, 1.0, low_open=True)] = 1e-3
    weight_decay: Annotated[float, Range(0.0, 1.0)] = 1e-4
    n_points: Annotated[int, Range(1, MAX_N_POINTS)] = 256  # points per cloud in training (sampled or padded)
    prior: Prior = "radial_gt_noisy"  # the training prior (PRIORS; the paper: 'radial_gt')
    eval_prior: Prior = "doppler"  # the test-time prior: the honest one
    alpha: Annotated[float, Range(0.0, MAX_WEIGHT)] = 1.0  # S_0 = alpha * prior + N(0, sigma^2)
    sigma: Annotated[float, Range(0.0, 10.0)] = 0.01  # m per frame
    gaussian_std_m: Annotated[float, Range(0.0, 10.0, low_open=True)] = 1.0  # the 'gaussian' prior's spread
    steps: Annotated[int, Range(1, MAX_STEPS)] = 10  # Euler steps of the sampler
    # where the sampler stops on the path (1: the paper's S_1); below 1 a share 1 - tau of the start is kept
    # (``flow_matching.euler``). Evaluation only, like ``steps``
    ode_end_time: Annotated[float, Range(0.0, 1.0, low_open=True)] = 1.0
    seed: Annotated[int, Range(0, 2**32 - 1)] = 0
    num_workers: Annotated[int, Range(0, MAX_WORKERS)] = 0  # data loader processes
    max_train_samples: Annotated[int | None, Range(1, MAX_COUNT)] = None
    augment: bool = True  # random turns about the radar's vertical axis and mirrors
    log_every: Annotated[int, Range(1, MAX_COUNT)] = 10
    val_split: str | None = None  # evaluate after every epoch on this split (logged, never selected on)
    val_max_samples: Annotated[int, Range(1, MAX_COUNT)] = 200  # at most this many validation pairs (evenly spaced)
    # stop once the last this-many epochs did not lower the validation EPE3D beyond its paired 95 % interval over
    # validation subjects (intervals.flattened; needs val_split); 0: train every one of ``epochs``
    stop_when_flat: Annotated[int, Range(0, MAX_EPOCHS)] = 0
    # the flat test compares the mean of the last this-many epochs with the same window stop_when_flat epochs earlier
    # (1: one epoch against one; wider: averages out a short validation set's epoch-to-epoch noise)
    flat_window: Annotated[int, Range(1, MAX_EPOCHS)] = 1
    noisy_prior_bin_m: Annotated[float, Range(0.0, 10.0)] = (
        VELOCITY_STEP_MPS / FRAME_RATE_HZ
    )  # radial_gt_noisy: the radar's velocity bin per frame
    # radial_gt_noisy: share of points whose sign is flipped
    noisy_prior_flip_prob: Annotated[float, Range(0.0, 1.0)] = 0.02
    # radial_gt_noisy: per-sample relative scale jitter
    noisy_prior_scale_std: Annotated[float, Range(0.0, 10.0)] = 0.05
    seg_weight: Annotated[float, Range(0.0, MAX_WEIGHT)] = (
        0.0  # weight of the part-segmentation cross-entropy beside the flow loss (diff-t)
    )
    # weight of the track start's own loss beside the flow loss: the per-coordinate MSE of S_0 (before its noise)
    # against the ground truth over the valid points, which trains ``model.track_head`` (the flow loss sees the
    # start detached)
    track_weight: Annotated[float, Range(0.0, MAX_WEIGHT)] = 0.0
    # diff-t training: each part's start is moved by one random translation across the line of sight, drawn from
    # N(0, part_noise_m^2 I) m per frame per part (``model.temporal.part_start_noise``), so that the flow network
    # learns to correct the whole-part errors a held-out track makes, not only per-point noise. 0: none
    part_noise_m: Annotated[float, Range(0.0, 1.0)] = 0.0
    # each batch one run of consecutive pairs of a sequence (``data.pair_runs``): shared frames are encoded once
    # (diff-t: the window's, and the pairs' own under 'frame' centring; diff: frame K + 1 of a pair is frame K of
    # the next, centred on the run's centre under 'source' centring, an approximation, see ``DiFF.encode_run``).
    # Off: faster, but worse beyond the seed spread (pipelines/results/run_batches_check.json)
    run_batches: bool = False
    # with run_batches: this many runs of batch_size / runs_per_batch pairs in each batch, together in the seeded
    # run order: fewer frames shared (B + runs_per_batch encoded for B pairs), more subjects and turns per batch
    runs_per_batch: Annotated[int, Range(1, 65536)] = 1

    def to_dict(self) -> dict:
        return asdict(self)


#: Mixed-precision choices: bfloat16 or float16 autocast, or full float32.
AMP_CHOICES = ("off", "bf16", "fp16")


@dataclass(frozen=True)
class RunOptions:
    """How a training run executes, apart from what it computes (``TrainConfig``). None of
    these is saved in the checkpoint, and each may change when a run resumes.

    device: 'auto' (CUDA when available, else the CPU), 'cpu', 'cuda', 'cuda:N' or 'mps'.
    amp: mixed precision, one of ``AMP_CHOICES`` (fp16 needs CUDA).
    compile_decoder: ``torch.compile`` the decoder, the part that runs at every ODE step.
    progress: progress bars and one line per epoch on the terminal.
    tensorboard: write TensorBoard event files of the run (``training.events``).
    log_dir: their folder; None: ``tb/`` inside the run folder.
    deterministic: torch's deterministic algorithms, so that a CUDA resume is exact (the
    CPU's kernels are deterministic without it)."""

    device: str = "auto"
    amp: str = "off"
    compile_decoder: bool = False
    progress: bool = True
    tensorboard: bool = True
    log_dir: str | None = None
    deterministic: bool = False


#: The temporal configs' windows besides K: causal 8 frames (K-6 .. K+1) and centred 10 frames (K-4 .. K+5, 4 frames
#: of latency), chosen by the part track's window curve on validation subjects (pipelines/results/tracks/report.md).
CAUSAL_WINDOW = (-6, -5, -4, -3, -2, -1, 1)
CENTRED_WINDOW = (-4, -3, -2, -1, 1, 2, 3, 4, 5)
#: The longest centred window of that curve, 16 frames (K-7 .. K+8, 7 frames of latency), for offline annotation
#: that can wait (the '-16' configs).
LONG_CENTRED_WINDOW = (-7, -6, -5, -4, -3, -2, -1, 1, 2, 3, 4, 5, 6, 7, 8)
#: The temporal configs' windows by their name's suffix ('cpu-t-causal', ...).
TEMPORAL_WINDOWS = {"causal": CAUSAL_WINDOW, "centred": CENTRED_WINDOW, "centred-16": LONG_CENTRED_WINDOW}
#: Parts of this project's annotation (``mmflow_data.skeleton.PART_NAMES``): the classes
#: of the temporal model's segmentation head.
ANNOTATION_PARTS = 20
#: The segmentation cross-entropy's weight: the flow loss is a per-coordinate MSE in m^2
#: per frame^2, about 5e-5 after an epoch, and the cross-entropy about 1 nat, so 1e-5
#: lets neither swamp the shared encoder's gradient.
SEG_WEIGHT = 1e-5
#: The temporal configs' segmentation head: linear-SiLU-linear through 64 channels, which labelled better than one
#: linear layer at no cost in flow (the temporal study, docs/models.md).
TEMPORAL_SEG_HIDDEN = 64


#: The multi-frame cost volume is off in the temporal configs: it made the training step 2.2x as slow (docs/models.md);
#: ``model.multi_frame_cost`` turns it on.
TEMPORAL_MULTI_FRAME_COST = False


#: The temporal configs' start noise sigma (m per frame), scaled to the part track's own error (a few mm): best of
#: 1, 3 and 10 mm on validation subjects (pipelines/results/tracks/report.md).
TEMPORAL_SIGMA_M = 0.003


def temporal_fields(window: tuple[int, ...]) -> dict:
    """The fields that make a two-frame config temporal DiFF over ``window``: the
    segmentation head (TEMPORAL_SEG_HIDDEN wide), the part-track start (lambda = 1), its
    start noise (TEMPORAL_SIGMA_M) and the segmentation loss."""
    return {
        "method": "diff-t",
        "seg_weight": SEG_WEIGHT,
        "sigma": TEMPORAL_SIGMA_M,
        "model": {
            "window_offsets": tuple(window),
            "parts": ANNOTATION_PARTS,
            "seg_hidden": TEMPORAL_SEG_HIDDEN,
            "track_gain": 1.0,
            "multi_frame_cost": TEMPORAL_MULTI_FRAME_COST,
        },
    }


#: The named temporal configs' learned track: the hidden width of its head (``model.track_head``) and the weight of
#: the start's own loss, the temporal study's setting; the learned track over the hand-built one, and the paper's
#: S_1 as their end time, are what the benchmark's validation end-time table chose (pipelines/results/report.md).
TEMPORAL_TRACK_HIDDEN, TEMPORAL_TRACK_WEIGHT = 64, 1.0
#: Overrides that give a named temporal config the hand-built track (the centroid fit alone, nothing learned).
HAND_BUILT_TRACK = {"track_weight": 0.0, "model": {"track_head": 0}}


def learned_track(fields: dict) -> dict:
    """Temporal config overrides ``fields`` with the learned track on (``model.track_head``)."""
    return {
        **fields,
        "track_weight": TEMPORAL_TRACK_WEIGHT,
        "model": {**fields["model"], "track_head": TEMPORAL_TRACK_HIDDEN},
    }


def temporal_config(base: TrainConfig, name: str, window: tuple[int, ...]) -> TrainConfig:
    """``base`` made temporal over ``window`` with the learned track (``learned_track(temporal_fields(window))``)
    and named ``name``."""
    over = learned_track(temporal_fields(window))
    return replace(
        base, name=name, **{k: v for k, v in over.items() if k != "model"}, model=replace(base.model, **over["model"])
    )


CONFIGS = {
    "cpu": TrainConfig(name="cpu", model=ModelConfig(k_encoder=12, k_cost=12), epochs=12, batch_size=8, n_points=256),
    "paper": TrainConfig(name="paper", model=ModelConfig(), epochs=200, batch_size=16, n_points=512),
    "milliflow": TrainConfig(
        name="milliflow",
        model=ModelConfig(k_encoder=6, k_cost=4, power_offset=0.0, power_scale=1.0),
        epochs=200,
        batch_size=32,
        n_points=128,
        prior="radial_gt",
        eval_prior="radial_gt",
    ),
    "tiny": TrainConfig(
        name="tiny",
        model=ModelConfig(
            width=16,
            cost_width=32,
            k_encoder=6,
            k_cost=6,
            heads=2,
            blocks=1,
            rational_groups=4,
            time_dim=16,
            decoder_widths=(32, 16),
        ),
        epochs=2,
        batch_size=4,
        n_points=64,
        log_every=1,
    ),
}
CONFIGS.update(
    {
        f"{base}-t-{kind}": temporal_config(CONFIGS[base], f"{base}-t-{kind}", window)
        for base in ("cpu", "paper", "tiny")
        for kind, window in TEMPORAL_WINDOWS.items()
    }
)


class ConfigError(UserError):
    """A training config (file, field or override) that is not valid; names the field."""


def _check_overrides(cls, d, where: str) -> None:
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a JSON object of fields, got {type(d).__name__}")
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise ConfigError(f"unknown {where} keys: {sorted(unknown)}")


def from_dict(d: dict) -> TrainConfig:
    """A TrainConfig from a (possibly partial) dict over the named config ``d['name']``
    (default 'cpu'); unknown keys and invalid values fail with ConfigError."""
    _check_overrides(TrainConfig, d, "training config")
    if not isinstance(d.get("name", "cpu"), str) or d.get("name", "cpu") not in CONFIGS:
        raise ConfigError(f"config field name = {d['name']!r}: not a named config to start from ({', '.join(CONFIGS)})")
    base = CONFIGS[d.get("name", "cpu")]
    model = base.model
    if "model" in d:
        _check_overrides(ModelConfig, d["model"], "model config")
        over = dict(d["model"])
        for key in ("decoder_widths", "window_offsets"):
            if isinstance(over.get(key), list):
                over[key] = tuple(over[key])
        model = replace(model, **over)
    cfg = replace(base, **{k: v for k, v in d.items() if k != "model"}, model=model)
    validate(cfg)
    return cfg


def from_saved(d: dict) -> TrainConfig:
    """The config a checkpoint or a results file saved (every field it had then). A field it
    lacks was added since: it takes its dataclass default, the behaviour from before it
    existed, never the named config's value of today, which may have moved on (a named
    config that turns a new switch on must not rebuild an older run with it)."""
    if not isinstance(d, dict) or not isinstance(d.get("model", {}), dict):
        raise ConfigError(f"a saved config must be a mapping with a model mapping, not {type(d).__name__}")
    defaults, model_defaults = asdict(TrainConfig()), asdict(ModelConfig())
    defaults.pop("model")
    return from_dict({**defaults, **d, "model": {**model_defaults, **d.get("model", {})}})


def _check_field(obj, name: str, hint, prefix: str) -> None:
    """Type, choices and range of one dataclass field as its type hint states them
    (``Literal`` choices, ``Annotated[..., Range]`` bounds, ``X | None``); ConfigError
    naming it."""
    v = getattr(obj, name)
    base, meta = (get_args(hint)[0], get_args(hint)[1:]) if get_origin(hint) is Annotated else (hint, ())
    if get_origin(base) in (Union, types.UnionType) and type(None) in get_args(base):
        if v is None:
            return
        base = next(a for a in get_args(base) if a is not type(None))
    field_name = prefix + name
    if get_origin(base) is Literal:
        if v not in get_args(base):
            raise ConfigError(f"config field {field_name} = {_shown(v)}: must be one of {', '.join(get_args(base))}")
        return
    if base not in (int, float, bool, str):  # tuples and the nested model: checked by validate
        return
    if base is int:
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif base is float:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    else:
        ok = isinstance(v, base)
    if not ok:
        raise ConfigError(f"config field {field_name} = {_shown(v)}: expected a finite {base.__name__}")
    for r in (m for m in meta if isinstance(m, Range)):
        if r.low is not None and (v < r.low or (v == r.low and r.low_open)):
            raise ConfigError(f"config field {field_name} = {_shown(v)}: must be {'>' if r.low_open else '>='} {r.low}")
        if r.high is not None and v > r.high:
            raise ConfigError(f"config field {field_name} = {_shown(v)}: must be at most {r.high}")


def _shown(value, limit: int = 80) -> str:
    """A config value as an error line shows it, cut to ``limit`` characters."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(value)} entries)" if hasattr(value, "__len__") else f"{text[:limit]}..."


def validate(cfg: TrainConfig) -> None:
    """ConfigError naming the first field of the wrong type, out of range, or not one
    of its choices."""
    if not isinstance(cfg.model, ModelConfig):
        raise ConfigError(f"config field model = {cfg.model!r}: expected an object of model fields")
    for cls, obj, prefix in ((TrainConfig, cfg, ""), (ModelConfig, cfg.model, "model.")):
        hints = get_type_hints(cls, include_extras=True)
        for f in fields(cls):
            if f.name != "model":
                _check_field(obj, f.name, hints[f.name], prefix)
    m = cfg.model
    widths = m.decoder_widths
    if (
        not isinstance(widths, (tuple, list))
        or not 1 <= len(widths) <= MAX_DEPTH
        or not all(
            isinstance(w, int) and not isinstance(w, bool) and 1 <= w <= MAX_WIDTH and w % m.rational_groups == 0
            for w in widths
        )
    ):
        raise ConfigError(
            f"config field model.decoder_widths = {_shown(widths)}: expected a list of 1 to {MAX_DEPTH} widths "
            f"from 1 to {MAX_WIDTH}, each divisible by model.rational_groups = {m.rational_groups}"
        )
    window_problem = _window_problem(m.window_offsets)
    if window_problem:
        raise ConfigError(f"config field model.window_offsets = {m.window_offsets!r}: {window_problem}")
    _check_temporal(cfg)
    if cfg.batch_size % cfg.runs_per_batch:
        raise ConfigError(
            f"config field runs_per_batch = {cfg.runs_per_batch}: must divide batch_size = {cfg.batch_size} "
            "(each batch holds that many runs of equal length)"
        )
    if cfg.stop_when_flat and not cfg.val_split:
        raise ConfigError(
            f"config field stop_when_flat = {cfg.stop_when_flat}: needs val_split, the validation "
            "subjects whose curve it stops on"
        )
    _check_cross_fields(cfg)
    if m.width % m.heads:
        raise ConfigError(f"config field model.heads = {m.heads}: must divide model.width = {m.width}")
    for name in ("width", "cost_width"):
        if getattr(m, name) % m.rational_groups:
            raise ConfigError(
                f"config field model.rational_groups = {m.rational_groups}: must divide "
                f"model.{name} = {getattr(m, name)}"
            )


#: The split that is never looked at while training: selecting on it would leak the test set.
TEST_SPLIT = "test"


def _check_cross_fields(cfg: TrainConfig) -> None:
    """ConfigError for values that are each in range but wrong together, or wrong in kind:
    more neighbours than points, an odd time embedding, a
    validation split that is the test split."""
    m = cfg.model
    for name in ("k_encoder", "k_cost"):
        if getattr(m, name) > cfg.n_points:
            raise ConfigError(
                f"config field model.{name} = {getattr(m, name)}: more neighbours than the n_points = "
                f"{cfg.n_points} points of a training cloud"
            )
    if m.time_dim % 2:
        raise ConfigError(f"config field model.time_dim = {m.time_dim}: must be even (sine and cosine halves)")
    if cfg.val_split == TEST_SPLIT:
        raise ConfigError(
            f"config field val_split = {cfg.val_split!r}: the test split is never evaluated while training "
            "(curves and stopping would select on it); use held-out validation subjects"
        )


def _window_problem(offsets) -> str | None:
    """What is wrong with a window's offsets, or None."""
    if not isinstance(offsets, (tuple, list)) or not all(
        isinstance(o, int) and not isinstance(o, bool) for o in offsets
    ):
        return "expected a list of frame offsets (integers)"
    if 1 not in offsets:
        return "must hold 1, the pair's target frame K + 1"
    if 0 in offsets:
        return "must not hold 0: frame K is the pair's source, always seen"
    if len(set(offsets)) != len(offsets):
        return "holds an offset twice"
    if max(abs(o) for o in offsets) > MAX_WINDOW_OFFSET:
        return f"reaches beyond {MAX_WINDOW_OFFSET} frames from K"
    return None


def _check_temporal(cfg: TrainConfig) -> None:
    """The temporal fields fit the method: the two-frame methods keep the defaults, and a
    track or a segmentation loss needs the segmentation head."""
    m = cfg.model
    if cfg.method == "flot" and cfg.run_batches:
        raise ConfigError(
            "config field run_batches = True: method 'flot' has no frame encoding to share; run batches are "
            "for 'diff' and 'diff-t'"
        )
    if cfg.method != "diff-t":
        for name, value, default in (
            ("model.window_offsets", m.window_offsets, (1,)),
            ("model.parts", m.parts, 0),
            ("model.seg_hidden", m.seg_hidden, 0),
            ("model.seg_window", m.seg_window, False),
            ("model.track_gain", m.track_gain, 0.0),
            ("seg_weight", cfg.seg_weight, 0.0),
            ("model.multi_frame_cost", m.multi_frame_cost, False),
            ("model.track_condition", m.track_condition, False),
            ("model.track_head", m.track_head, 0),
            ("model.track_rotation", m.track_rotation, False),
            ("track_weight", cfg.track_weight, 0.0),
            ("part_noise_m", cfg.part_noise_m, 0.0),
        ):
            if (tuple(value) if isinstance(default, tuple) else value) != default:
                raise ConfigError(
                    f"config field {name} = {value!r}: only method 'diff-t' (the temporal model) "
                    f"uses it; method {cfg.method!r} needs {default!r}"
                )
        return
    for name, value in (
        ("model.track_gain", m.track_gain),
        ("seg_weight", cfg.seg_weight),
        ("model.seg_hidden", m.seg_hidden),
        ("model.seg_window", m.seg_window),
        ("model.track_condition", m.track_condition),
        ("model.track_head", m.track_head),
        ("track_weight", cfg.track_weight),
        ("part_noise_m", cfg.part_noise_m),
    ):
        if value > 0 and m.parts == 0:
            raise ConfigError(f"config field {name} = {value!r}: needs the segmentation head (model.parts > 0)")
    for name, value in (("model.track_head", m.track_head), ("track_weight", cfg.track_weight)):
        if value > 0 and m.track_gain == 0:
            raise ConfigError(f"config field {name} = {value!r}: needs the part-track start (model.track_gain > 0)")
    if m.track_rotation and not m.track_head:
        raise ConfigError("config field model.track_rotation = True: needs the learned track (model.track_head > 0)")
    if m.track_head and cfg.track_weight == 0:
        raise ConfigError(
            f"config field model.track_head = {m.track_head}: needs track_weight > 0, the only loss that trains it"
        )


def protocol(m: ModelConfig) -> str:
    """'two-frame', 'causal' or 'centred' (``PROTOCOLS``) of a model's window."""
    if tuple(m.window_offsets) == (1,):
        return "two-frame"
    return "causal" if max(m.window_offsets) == 1 else "centred"


def latency_frames(m: ModelConfig) -> int:
    """Frames after K + 1 a prediction waits for (0 for two-frame and causal windows)."""
    return max(m.window_offsets) - 1


#: The largest config file read (bytes): a config is about 2 kB of JSON.
MAX_CONFIG_BYTES = 1 << 20


def load_config(name_or_path: str, **overrides) -> TrainConfig:
    """A named config (``CONFIGS``) or a JSON file, with field overrides (``model_<field>``
    for model fields); ConfigError naming the file or field at fault."""
    if name_or_path in CONFIGS:
        cfg = CONFIGS[name_or_path]
    else:
        p = Path(name_or_path)
        if not p.is_file():
            raise ConfigError(f"{p}: no such config file (named configs: {', '.join(CONFIGS)})")
        try:
            cfg = from_dict(json.loads(read_bounded(p, MAX_CONFIG_BYTES, "config file").decode("utf-8")))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: not valid JSON ({exc})") from None
        except RecursionError:
            raise ConfigError(f"{p}: JSON nested too deeply to be a config") from None
        except InputError as exc:
            raise ConfigError(str(exc)) from None
        except ConfigError as exc:
            raise ConfigError(f"{p}: {exc}") from None
    model_over = {k[6:]: v for k, v in overrides.items() if k.startswith("model_") and v is not None}
    top = {k: v for k, v in overrides.items() if not k.startswith("model_") and v is not None}
    cfg = replace(cfg, **top, model=replace(cfg.model, **model_over))
    validate(cfg)
    return cfg
