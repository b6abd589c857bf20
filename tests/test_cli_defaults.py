"""Every command-line default that restates a config dataclass field equals that field's
default, so that the two cannot drift apart."""

from dataclasses import MISSING, fields

import click
import pytest

from diff_model.cli import main as diff_model
from diff_model.config import TrainConfig
from mmflow_data.annotate import AnnotateConfig
from mmflow_data.cli import main as mmflow
from mmflow_data.export import ExportConfig
from mmflow_data.prepare import PrepareConfig
from mmflow_data.synth.radar import RadarConfig
from mmflow_data.synth.write import SynthConfig

#: (group, command, the configs its options set, option name -> field name where they differ)
COMMANDS = [
    (mmflow, "synth", (SynthConfig, RadarConfig), {}),
    (mmflow, "prepare", (AnnotateConfig, PrepareConfig), {"flow_rule": "flow"}),
    (mmflow, "inspect", (AnnotateConfig, PrepareConfig), {"flow_rule": "flow"}),
    (mmflow, "doppler-check", (AnnotateConfig, PrepareConfig), {"flow_rule": "flow", "split": None}),  # the fit's
    (mmflow, "export", (ExportConfig,), {}),
    (diff_model, "eval", (TrainConfig,), {"prior": "eval_prior"}),
    (diff_model, "predict", (TrainConfig,), {"prior": "eval_prior"}),
]


def _same(option_default, field_default) -> bool:
    """Equal once the option's text or list form is read as the field's type."""
    if isinstance(field_default, tuple):
        parts = option_default.split(",") if isinstance(option_default, str) else option_default
        return tuple(type(f)(o) for o, f in zip(parts, field_default)) == field_default and len(parts) == len(
            field_default
        )
    if isinstance(field_default, float) and isinstance(option_default, str):
        return float(option_default) == field_default
    return option_default == field_default


@pytest.mark.parametrize("group, name, configs, renames", COMMANDS, ids=[c[1] for c in COMMANDS])
def test_cli_defaults_equal_the_config_fields(group, name, configs, renames):
    command = group.commands[name]
    ctx = click.Context(command)
    defaults = {f.name: f.default for c in configs for f in fields(c) if f.default is not MISSING}
    compared = 0
    for opt in command.params:
        field = renames.get(opt.name, opt.name)
        if not isinstance(opt, click.Option) or field not in defaults or opt.is_flag:
            continue
        default = opt.get_default(ctx)
        if default is None or default == () or opt.multiple:
            continue  # no default of its own (or a repeated option, empty unless given): the config's applies
        assert _same(default, defaults[field]), f"{name} --{opt.name}: {default!r} != {defaults[field]!r}"
        compared += 1
    assert compared >= 2, f"{name}: only {compared} options compared"
