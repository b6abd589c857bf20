"""Model and training configurations. Named configs: 'cpu' (learns in minutes on 2
cores), 'paper' (the DiFF paper's mmBody settings), 'milliflow' (the paper's and the
authors' milliFlow settings: N = 128, k = 6 / 4, batch 32, the radial prior derived from
the ground truth, an oracle at test time), 'tiny' (tests); a JSON file may override any
field."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from mmflow_data.errors import UserError

#: Start-state priors: the measured Doppler prior, the radial projection of the ground
#: truth, that projection with simulated measurement error (quantised to the radar's
#: velocity bin, random sign flips and a scale jitter), or Gaussian noise (the "w/o
#: Doppler prior" ablation).
PRIORS = ("doppler", "radial_gt", "radial_gt_noisy", "gaussian")
#: Trainable methods (``diff_model.methods.METHODS`` holds their model, loss and predictor).
METHOD_NAMES = ("diff", "flot")
#: Layer kinds: KAN (linear + grouped rational) or MLP (linear + GELU).
ACTIVATIONS = ("kan", "mlp")
#: Conditioning: c_t recomputed from S_t at every step (dynamic) or c_0 from S_0 (static).
CONDITIONINGS = ("dynamic", "static")
#: Priors derived from the ground truth: a test-time result with one is an oracle result.
ORACLE_PRIORS = {"radial_gt": "oracle radial prior (derived from the ground truth)",
                 "radial_gt_noisy": "oracle radial prior with simulated noise (derived from the ground truth)"}
#: What the encoder sees of position: xyz centred on PC1's mean (translation-free, the
#: line of sight lost), absolute radar-frame xyz, or centred xyz plus the unit line of
#: sight r_hat (which part of S_t is radial).
INPUT_GEOMETRIES = ("centred", "absolute", "centred_rhat")
#: Cost-volume warping: the source moved forward by S (neighbours in the target), or the
#: target moved back by S interpolated at each target point from its 3 nearest warped
#: source points (the paper's PC-Warp), neighbours around the unmoved source.
WARPS = ("forward", "backward")


@dataclass(frozen=True)
class ModelConfig:
    """Widths follow the paper: 64-d encoder features, 128-d cost volume, condition
    c = [cost (128), source features (64)]. flow_scale_m: flows are divided by it inside
    the network (inputs) and multiplied back (outputs).

    ``input_geometry`` is 'centred', the paper's: on the calibrated radar it beat
    'centred_rhat' (one study seed at 672 pairs, and 5.97 against 6.09 mm over 2 seeds at
    the benchmark's 4096 pairs, spreads 0.05 and 0.10), although 'centred_rhat' had won
    the first study, on the radar before calibration. Departs from the authors' code: the
    decoder is 128 -> 64 where theirs is 512 -> 256 (``decoder_widths``), and the cost
    volume warps forward (``warp``; 'backward' is the paper's PC-Warp); neither
    alternative was better in the first study."""

    width: int = 64                  # encoder feature width
    cost_width: int = 128            # cost-volume width
    k_encoder: int = 24              # neighbours of each point in the encoder's KAN blocks
    k_cost: int = 16                 # target neighbours of each source point in the cost volume
    heads: int = 4                   # global-attention heads
    blocks: int = 3                  # KAN blocks of the encoder
    activation: str = "kan"          # one of ACTIVATIONS
    conditioning: str = "dynamic"    # one of CONDITIONINGS
    use_features: bool = True        # append velocity and power to xyz (False: xyz only)
    input_geometry: str = "centred"  # one of INPUT_GEOMETRIES (the paper's)
    warp: str = "forward"            # one of WARPS
    decoder_widths: tuple[int, ...] = (128, 64)  # hidden KAN widths of the decoder, c_dim -> ... -> head
    rational_groups: int = 8
    rational_m: int = 5
    rational_n: int = 4
    time_dim: int = 64
    flow_scale_m: float = 0.05
    power_offset: float = 110.0      # features: (power - offset) / scale; intensity for milliFlow
    power_scale: float = 15.0


@dataclass(frozen=True)
class TrainConfig:
    """prior: the training start state. The default, 'radial_gt_noisy', is the radial
    projection of the ground truth with simulated measurement error (quantised to the
    velocity bin, sign flips, scale jitter); it departs from the paper's text ('radial_gt')
    and from the authors' code (the measured Doppler, 'doppler'), and was adopted because
    it beat 'radial_gt' by more than the seed spread in the model study, where 'doppler'
    did not. alpha, sigma: S_0 = alpha * prior + N(0, sigma^2); eval_prior is the honest
    test-time default (the measured Doppler prior)."""

    name: str = "cpu"
    method: str = "diff"             # one of METHOD_NAMES (FLOT, the baseline, through the same trainer)
    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = 12
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    n_points: int = 256              # points per cloud in training (sampled or padded)
    prior: str = "radial_gt_noisy"   # the training prior (PRIORS; the paper: 'radial_gt')
    eval_prior: str = "doppler"      # the test-time prior: the honest one
    alpha: float = 1.0               # S_0 = alpha * prior + N(0, sigma^2)
    sigma: float = 0.01              # m per frame
    gaussian_std_m: float = 1.0      # the 'gaussian' prior's spread
    steps: int = 10                  # Euler steps of the sampler
    seed: int = 0
    num_workers: int = 0             # data loader processes
    max_train_samples: int | None = None
    augment: bool = True             # random turns about the radar's vertical axis and mirrors
    log_every: int = 10
    val_split: str | None = None     # evaluate after every epoch on this split (logged, never selected on)
    val_max_samples: int = 200       # at most this many validation pairs (evenly spaced)
    noisy_prior_bin_m: float = 0.070953369 / 30.0  # radial_gt_noisy: the radar's velocity bin per frame at 30 fps
    noisy_prior_flip_prob: float = 0.02  # radial_gt_noisy: share of points whose sign is flipped
    noisy_prior_scale_std: float = 0.05  # radial_gt_noisy: per-sample relative scale jitter

    def to_dict(self) -> dict:
        return asdict(self)


CONFIGS = {
    "cpu": TrainConfig(name="cpu", model=ModelConfig(k_encoder=12, k_cost=12), epochs=12, batch_size=8, n_points=256),
    "paper": TrainConfig(name="paper", model=ModelConfig(), epochs=200, batch_size=16, n_points=512),
    "milliflow": TrainConfig(name="milliflow", model=ModelConfig(k_encoder=6, k_cost=4, power_offset=0.0,
                                                                 power_scale=1.0),
                             epochs=200, batch_size=32, n_points=128, prior="radial_gt", eval_prior="radial_gt"),
    "tiny": TrainConfig(name="tiny", model=ModelConfig(width=16, cost_width=32, k_encoder=6, k_cost=6, heads=2,
                                                       blocks=1, rational_groups=4, time_dim=16,
                                                       decoder_widths=(32, 16)),
                        epochs=2, batch_size=4, n_points=64, log_every=1),
}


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
    if d.get("name", "cpu") not in CONFIGS:
        raise ConfigError(f"config field name = {d['name']!r}: not a named config to start from "
                          f"({', '.join(CONFIGS)})")
    base = CONFIGS[d.get("name", "cpu")]
    model = base.model
    if "model" in d:
        _check_overrides(ModelConfig, d["model"], "model config")
        over = dict(d["model"])
        if isinstance(over.get("decoder_widths"), list):
            over["decoder_widths"] = tuple(over["decoder_widths"])
        model = replace(model, **over)
    cfg = replace(base, **{k: v for k, v in d.items() if k != "model"}, model=model)
    validate(cfg)
    return cfg


#: Lower bounds of numeric fields: (field, minimum, whether the minimum itself is allowed).
_BOUNDS = {"epochs": (1, True), "batch_size": (1, True), "n_points": (1, True), "lr": (0.0, False),
           "weight_decay": (0.0, True), "sigma": (0.0, True), "gaussian_std_m": (0.0, False), "steps": (1, True),
           "num_workers": (0, True), "log_every": (1, True), "max_train_samples": (1, True),
           "width": (1, True), "cost_width": (1, True), "k_encoder": (1, True), "k_cost": (1, True),
           "heads": (1, True), "blocks": (0, True), "rational_groups": (1, True), "rational_m": (0, True),
           "rational_n": (1, True), "time_dim": (2, True), "flow_scale_m": (0.0, False),
           "power_scale": (0.0, False), "val_max_samples": (1, True), "noisy_prior_bin_m": (0.0, True),
           "noisy_prior_flip_prob": (0.0, True), "noisy_prior_scale_std": (0.0, True), "seed": (0, True)}


#: The largest N a config may sample per cloud: the neighbour blocks and the attention
#: grow with it, and beyond this one step no longer fits a CPU's patience or a GPU's memory
#: (the paper trains at 512; the largest real mmBody crops hold a few thousand returns).
MAX_N_POINTS = 16384
#: Upper bounds of numeric fields (inclusive); the seed must fit numpy's and torch's seeds.
_UPPER = {"n_points": MAX_N_POINTS, "seed": 2**32 - 1, "batch_size": 65536, "k_encoder": 256, "k_cost": 256}


def _check_field(obj, f, prefix: str) -> None:
    """Type and range of one dataclass field; ConfigError naming it."""
    import math

    v = getattr(obj, f.name)
    name = prefix + f.name
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if (v is None and "None" in kind) or "tuple" in kind:  # tuples are checked by validate
        return
    if "int" in kind and "float" not in kind:
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif "float" in kind:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    elif "bool" in kind:
        ok = isinstance(v, bool)
    elif "str" in kind:
        ok = isinstance(v, str)
    else:
        return
    if not ok:
        raise ConfigError(f"config field {name} = {v!r}: expected a finite {kind.replace(' | None', '')}")
    if f.name in _BOUNDS:
        lo, inclusive = _BOUNDS[f.name]
        if v < lo or (v == lo and not inclusive):
            raise ConfigError(f"config field {name} = {v!r}: must be {'>=' if inclusive else '>'} {lo}")
    if f.name in _UPPER and v > _UPPER[f.name]:
        raise ConfigError(f"config field {name} = {v!r}: must be at most {_UPPER[f.name]}")


def validate(cfg: TrainConfig) -> None:
    """ConfigError naming the first field of the wrong type, out of range, or not one
    of its choices."""
    if not isinstance(cfg.model, ModelConfig):
        raise ConfigError(f"config field model = {cfg.model!r}: expected an object of model fields")
    for f in fields(TrainConfig):
        if f.name != "model":
            _check_field(cfg, f, "")
    for f in fields(ModelConfig):
        _check_field(cfg.model, f, "model.")
    for name, value, choices in (("method", cfg.method, METHOD_NAMES), ("prior", cfg.prior, PRIORS),
                                 ("eval_prior", cfg.eval_prior, PRIORS),
                                 ("model.activation", cfg.model.activation, ACTIVATIONS),
                                 ("model.conditioning", cfg.model.conditioning, CONDITIONINGS),
                                 ("model.input_geometry", cfg.model.input_geometry, INPUT_GEOMETRIES),
                                 ("model.warp", cfg.model.warp, WARPS)):
        if value not in choices:
            raise ConfigError(f"config field {name} = {value!r}: must be one of {', '.join(choices)}")
    m = cfg.model
    widths = m.decoder_widths
    if not isinstance(widths, (tuple, list)) or not widths or not all(
            isinstance(w, int) and not isinstance(w, bool) and w >= 1 and w % m.rational_groups == 0 for w in widths):
        raise ConfigError(f"config field model.decoder_widths = {widths!r}: expected a list of positive widths, "
                          f"each divisible by model.rational_groups = {m.rational_groups}")
    if m.width % m.heads:
        raise ConfigError(f"config field model.heads = {m.heads}: must divide model.width = {m.width}")
    for name in ("width", "cost_width"):
        if getattr(m, name) % m.rational_groups:
            raise ConfigError(f"config field model.rational_groups = {m.rational_groups}: must divide "
                              f"model.{name} = {getattr(m, name)}")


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
            cfg = from_dict(json.loads(p.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: not valid JSON ({exc})") from None
        except ConfigError as exc:
            raise ConfigError(f"{p}: {exc}") from None
    model_over = {k[6:]: v for k, v in overrides.items() if k.startswith("model_") and v is not None}
    top = {k: v for k, v in overrides.items() if not k.startswith("model_") and v is not None}
    cfg = replace(cfg, **top, model=replace(cfg.model, **model_over))
    validate(cfg)
    return cfg
