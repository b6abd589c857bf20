"""diff_model.config: every config value is checked by its meaning before training starts,
and a bad one is one line naming the field."""

import json

import pytest
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import ConfigError, from_dict, load_config
from tests.conftest import one_line_error


@pytest.mark.parametrize(
    "cfg,needle",
    [
        ({"epochs": "two"}, "epochs"),
        ({"model": 5}, "model"),
        ({"batch_size": 0}, "batch_size"),
        ({"lr": -1}, "lr"),
        ({"model": {"heads": 3}}, "heads"),
        ({"name": "tiny", "val_split": "nosuch"}, "val_split = 'nosuch': "),
        ({"name": "papr"}, "not a named config"),
        ({"n_points": 200000}, "at most"),
        ({"seed": -1}, "seed"),
        ({"seed": 10**23}, "seed"),
        ({"name": "tiny", "n_points": 2, "model": {"k_encoder": 6}}, "model.k_encoder = 6: more neighbours than"),
        ({"name": "tiny", "noisy_prior_flip_prob": 5}, "noisy_prior_flip_prob = 5: must be at most 1.0"),
        ({"name": "tiny", "model": {"time_dim": 3}}, "model.time_dim = 3: must be even"),
        ({"name": "tiny", "val_split": "test", "stop_when_flat": 2}, "val_split = 'test': the test split"),
        ({"name": "tiny", "sigma": 1e308}, "config field sigma = 1e+308: must be at most 10.0"),
        ({"name": "tiny", "weight_decay": 1e308}, "config field weight_decay = 1e+308: must be at most 1.0"),
        ({"name": "tiny", "model": {"flow_scale_m": 1e308}}, "model.flow_scale_m = 1e+308: must be at most"),
        ({"name": "tiny", "model": {"width": 1048576}}, "model.width = 1048576: must be at most 4096"),
        ({"name": "tiny", "model": {"warp": "sideways"}}, "model.warp = 'sideways': must be one of forward, backward"),
        ({"name": "tiny", "alpha": "x"}, "config field alpha = 'x': expected a finite float"),
        ({"name": "tiny", "max_train_samples": None, "lr": 0.0}, "config field lr = 0.0: must be > 0.0"),
        ({"name": "tiny", "model": {"blocks": 100000}}, "model.blocks = 100000: must be at most 64"),
        ({"name": "tiny", "model": {"decoder_widths": [8] * 100000}}, "(100000 entries): expected a list of 1 to 64"),
        ({"name": "tiny", "model": {"rational_m": 10**8}}, "model.rational_m = 100000000: must be at most 16"),
        ({"name": ["tiny"]}, "config field name = ['tiny']: not a named config"),
        ({"name": {"tiny": 1}}, "config field name = {'tiny': 1}: not a named config"),
        ({"name": "tiny", "alpha": 1e300}, "config field alpha = 1e+300: must be at most 100.0"),
        ({"name": "tiny", "model": {"power_scale": 1e-320}}, "model.power_scale = 1e-320: must be >= 0.001"),
        ({"name": "tiny", "epochs": 10**12}, "config field epochs = 1000000000000: must be at most 100000"),
    ],
)
def test_a_bad_config_value_is_one_line_before_the_first_epoch(shard_dir, tmp_path, cfg, needle):
    """Types, ranges, values that contradict each other, and ones that would mislead (the
    test split as the validation split) or never finish (a width of a million)."""
    f = tmp_path / "c.json"
    f.write_text(json.dumps(cfg))
    out = tmp_path / "r"
    one_line_error(
        CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", str(f), "--out", str(out)]), needle
    )
    assert not (out / "metrics.jsonl").exists()


def test_the_choice_lists_are_the_fields_own_types():
    """One definition: the tuples that click offers are read from the fields' Literal types."""
    from typing import get_args, get_type_hints

    from diff_model.config import ACTIVATIONS, PRIORS, WARPS, ModelConfig, TrainConfig

    model, train = get_type_hints(ModelConfig), get_type_hints(TrainConfig)
    assert get_args(model["activation"]) == ACTIVATIONS and get_args(model["warp"]) == WARPS
    assert get_args(train["prior"]) == get_args(train["eval_prior"]) == PRIORS


def test_every_numeric_field_has_an_upper_bound():
    """A mistyped size (blocks 100000, rational_m 1e8) is named by validate, not met as a
    minute of building and an allocator error: every int and float field has a Range with
    a high end (max_train_samples: None means all)."""
    from typing import Annotated, get_args, get_origin, get_type_hints

    from diff_model.config import ModelConfig, Range, TrainConfig

    for cls in (ModelConfig, TrainConfig):
        for name, hint in get_type_hints(cls, include_extras=True).items():
            base = get_args(hint)[0] if get_origin(hint) is Annotated else hint
            if get_origin(base) is not tuple and {int, float} & set(get_args(base) or (base,)):
                ranges = [m for m in get_args(hint)[1:] if isinstance(m, Range)]
                assert ranges and ranges[0].high is not None, f"{cls.__name__}.{name} has no upper bound"


def test_load_config_overrides():
    c = load_config("paper", epochs=3, model_activation="mlp")
    assert c.epochs == 3 and c.model.activation == "mlp" and c.batch_size == 16 and c.lr == 1e-3
    with pytest.raises(ValueError, match="no such config"):
        load_config("nope")


@pytest.mark.slow
def test_a_huge_learning_rate_is_named_before_training(shard_dir, tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"name": "tiny", "lr": 1e300, "max_train_samples": 8}))
    one_line_error(
        CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), "--config", str(f), "--out", str(tmp_path / "r")]),
        "config field lr = 1e+300: must be at most 1.0",
    )
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_run_batches_are_refused_on_flot_and_centring_is_a_choice():
    with pytest.raises(ConfigError, match="method 'flot' has no frame encoding"):
        from_dict({"name": "tiny", "method": "flot", "run_batches": True})
    with pytest.raises(ConfigError, match="model.centring"):
        from_dict({"name": "tiny", "model": {"centring": "pair"}})


def test_a_saved_config_lacking_a_field_added_since_takes_its_default_not_the_named_configs():
    from dataclasses import asdict

    from diff_model.config import CONFIGS, TrainConfig, from_saved

    named = CONFIGS["cpu-t-centred-16"]
    assert from_saved(asdict(named)) == named  # a complete saved config reads back as it was
    older = asdict(named)
    for field in ("ode_end_time", "track_weight"):  # as a run saved before the fields existed
        older.pop(field)
    for field in ("track_gain", "track_head"):
        older["model"].pop(field)
    cfg = from_saved(older)
    assert cfg.ode_end_time == TrainConfig().ode_end_time == 1.0 and cfg.track_weight == 0.0 != named.track_weight
    assert cfg.model.track_head == 0 != named.model.track_head
    assert (
        cfg.model.track_gain == 0.0 != named.model.track_gain and cfg.model.window_offsets == named.model.window_offsets
    )
    with pytest.raises(ConfigError, match="must be a mapping"):
        from_saved({"name": "cpu", "model": [1]})
