"""Model and training configurations. Named configs: 'cpu' (learns in minutes on 2
cores), 'paper' (the DiFF paper's mmBody settings), 'milliflow' (the paper's and the
authors' milliFlow settings: N = 128, k = 6 / 4, batch 32, the radial prior derived from
the ground truth, an oracle at test time), 'tiny' (tests); a JSON file may override any
field."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

PRIORS = ("doppler", "radial_gt", "gaussian")
#: Priors derived from the ground truth: a test-time result with one is an oracle result.
ORACLE_PRIORS = {"radial_gt": "oracle radial prior (derived from the ground truth)"}


@dataclass(frozen=True)
class ModelConfig:
    """Widths follow the paper: 64-d encoder features, 128-d cost volume, condition
    c = [cost (128), source features (64)]. flow_scale_m: flows are divided by it inside
    the network (inputs) and multiplied back (outputs)."""

    width: int = 64
    cost_width: int = 128
    k_encoder: int = 24
    k_cost: int = 16
    heads: int = 4
    blocks: int = 3
    activation: str = "kan"          # kan | mlp
    conditioning: str = "dynamic"    # dynamic | static
    use_features: bool = True        # append velocity and power to xyz
    rational_groups: int = 8
    rational_m: int = 5
    rational_n: int = 4
    time_dim: int = 64
    flow_scale_m: float = 0.05
    power_offset: float = 110.0      # features: (power - offset) / scale; intensity for milliFlow
    power_scale: float = 15.0


@dataclass(frozen=True)
class TrainConfig:
    """prior: 'radial_gt' trains from the radial projection of the ground truth (the paper's
    mmBody choice); alpha, sigma: S_0 = alpha * prior + N(0, sigma^2); eval_prior is the
    honest test-time default."""

    name: str = "cpu"
    method: str = "diff"             # diff | flot (the baseline, through the same trainer)
    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = 12
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    n_points: int = 256
    prior: str = "radial_gt"
    eval_prior: str = "doppler"
    alpha: float = 1.0
    sigma: float = 0.01
    gaussian_std_m: float = 1.0
    steps: int = 10
    seed: int = 0
    num_workers: int = 0
    max_train_samples: int | None = None
    augment: bool = True             # random turns about the radar's vertical axis and mirrors
    log_every: int = 10

    def to_dict(self) -> dict:
        return asdict(self)


CONFIGS = {
    "cpu": TrainConfig(name="cpu", model=ModelConfig(k_encoder=12, k_cost=12), epochs=12, batch_size=8, n_points=256),
    "paper": TrainConfig(name="paper", model=ModelConfig(), epochs=200, batch_size=16, n_points=512),
    "milliflow": TrainConfig(name="milliflow", model=ModelConfig(k_encoder=6, k_cost=4, power_offset=0.0,
                                                                 power_scale=1.0),
                             epochs=200, batch_size=32, n_points=128, prior="radial_gt", eval_prior="radial_gt"),
    "tiny": TrainConfig(name="tiny", model=ModelConfig(width=16, cost_width=32, k_encoder=6, k_cost=6, heads=2,
                                                       blocks=1, rational_groups=4, time_dim=16),
                        epochs=2, batch_size=4, n_points=64, log_every=1),
}


def from_dict(d: dict) -> TrainConfig:
    """A TrainConfig from a (possibly partial) dict over the 'cpu' defaults; unknown keys fail."""
    base = CONFIGS.get(d.get("name", "cpu"), CONFIGS["cpu"])
    known = {f.name for f in fields(TrainConfig)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown training config keys: {sorted(unknown)}")
    model = base.model
    if "model" in d:
        mk = {f.name for f in fields(ModelConfig)}
        bad = set(d["model"]) - mk
        if bad:
            raise ValueError(f"unknown model config keys: {sorted(bad)}")
        model = replace(model, **d["model"])
    cfg = replace(base, **{k: v for k, v in d.items() if k != "model"}, model=model)
    validate(cfg)
    return cfg


def validate(cfg: TrainConfig) -> None:
    if cfg.method not in ("diff", "flot"):
        raise ValueError("method must be 'diff' or 'flot'")
    if cfg.prior not in PRIORS or cfg.eval_prior not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}")
    if cfg.model.activation not in ("kan", "mlp"):
        raise ValueError("model.activation must be 'kan' or 'mlp'")
    if cfg.model.conditioning not in ("dynamic", "static"):
        raise ValueError("model.conditioning must be 'dynamic' or 'static'")


def load_config(name_or_path: str, **overrides) -> TrainConfig:
    """A named config ('cpu', 'paper', 'tiny') or a JSON file, with field overrides."""
    if name_or_path in CONFIGS:
        cfg = CONFIGS[name_or_path]
    else:
        p = Path(name_or_path)
        if not p.is_file():
            raise ValueError(f"{p}: no such config file (named configs: {', '.join(CONFIGS)})")
        try:
            cfg = from_dict(json.loads(p.read_text()))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{p}: not valid JSON ({exc})") from None
    model_over = {k[6:]: v for k, v in overrides.items() if k.startswith("model_") and v is not None}
    top = {k: v for k, v in overrides.items() if not k.startswith("model_") and v is not None}
    cfg = replace(cfg, **top, model=replace(cfg.model, **model_over))
    validate(cfg)
    return cfg
