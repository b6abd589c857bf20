"""The command-line options of the flat-curve stopping rule (``TrainConfig.stop_when_flat``
and ``flat_window``, ``intervals.flattened``), shared by ``diff-model train`` and the
benchmark. Only click: the benchmark's report-only path must not import torch."""

from __future__ import annotations

import click


def stop_rule_options(patience: int | None = None, window: int | None = None):
    """A decorator adding ``--stop-when-flat`` and ``--flat-window`` with these defaults
    (None: the config's, and no default shown)."""

    def config_default(value) -> str:
        return "" if value is not None else "; default: the config's"

    def add(command):
        command = click.option(
            "--flat-window",
            type=click.IntRange(min=1),
            default=window,
            show_default=window is not None,
            help="Epochs averaged on each side of the flat test: the mean of the last this-many against the same "
            f"window --stop-when-flat epochs earlier (1: epoch against epoch{config_default(window)}).",
        )(command)
        return click.option(
            "--stop-when-flat",
            type=click.IntRange(min=0),
            default=patience,
            show_default=patience is not None,
            help="Needs validation subjects: stop once this many epochs in a row did not lower the validation "
            "EPE3D beyond its paired 95 % interval over the validation subjects "
            f"(0: train every epoch{config_default(patience)}).",
        )(command)

    return add
