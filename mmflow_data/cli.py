"""The ``mmflow`` command line: a thin click layer over the library."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from .mmbody import MmBodyError, MmBodyRoot, validate_sequence


def _fail(msg: str) -> None:
    click.echo(f"error: {msg}", err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main():
    """mmflow: turn raw mmBody radar recordings into ground-truth human motion flow.

    Typical run: ``mmflow synth RAW`` (or a real download), ``mmflow validate RAW``,
    ``mmflow prepare RAW SHARDS``, then ``mmflow inspect`` / ``mmflow stats``.
    """


@main.command()
@click.argument("raw_root", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def validate(raw_root: Path, as_json: bool):
    """Check an mmBody root and count frames, gaps, invalid frames and pairs per sequence."""
    try:
        root = MmBodyRoot(raw_root)
    except MmBodyError as exc:
        _fail(str(exc))
    reports = [validate_sequence(s) for s in root]
    if as_json:
        click.echo(json.dumps({"root": str(raw_root), "sequences": reports}, indent=1))
        return
    click.echo(f"{'sequence':32s} {'frames':>6s} {'gaps':>4s} {'invalid':>7s} {'pairs':>5s}  radar points min/median/max")
    for r in reports:
        p = r["radar_points"]
        click.echo(f"{r['sequence']:32s} {r['frames']:6d} {len(r['gaps']):4d} {len(r['invalid_frames']):7d} "
                   f"{r['pairs']:5d}  {p['min']}/{p['median']:.0f}/{p['max']}")
        for e in r["errors"]:
            click.echo(f"    unreadable: {e}")
    total = sum(r["pairs"] for r in reports)
    click.echo(f"{len(reports)} sequences, {total} valid pairs")


@main.command()
@click.argument("out_root", type=click.Path(path_type=Path))
@click.option("--sequences", "train_sequences", default=4, show_default=True, help="Train sequences (one subject each).")
@click.option("--test-scenes", default="lab1", show_default=True, help="Comma-separated test scenes.")
@click.option("--test-sequences", default=1, show_default=True, help="Sequences per test scene (unseen subjects).")
@click.option("--frames", default=60, show_default=True, help="Frames per sequence.")
@click.option("--seed", default=0, show_default=True, help="Random seed; the same seed gives identical files.")
@click.option("--fps", default=30.0, show_default=True, help="Frame rate (Hz).")
@click.option("--doppler-sign", type=click.Choice(["1", "-1"]), default="1", show_default=True,
              help="+1: column 4 is the range rate (receding positive); -1 the opposite.")
@click.option("--distance-m", nargs=2, type=float, default=(2.5, 5.0), show_default=True,
              help="Subject distance range from the radar (m).")
@click.option("--power-noise-db", default=2.0, show_default=True, help="Power noise (dB, std).")
@click.option("--dropout", default=0.15, show_default=True, help="Probability that a passing cell is dropped.")
@click.option("--body-model", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="An SMPL-X model file (SMPLX_*.npz) to use instead of the procedural body.")
@click.option("--overwrite", is_flag=True, help="Replace train/ and test/ of a non-empty OUT_ROOT.")
def synth(out_root, train_sequences, test_scenes, test_sequences, frames, seed, fps, doppler_sign,
          distance_m, power_noise_db, dropout, body_model, overwrite):
    """Write a synthetic mmBody root (real raw layout plus a truth/ sidecar) to OUT_ROOT."""
    from .synth import RadarConfig, SynthConfig, synthesize

    cfg = SynthConfig(train_sequences=train_sequences,
                      test_scenes=tuple(s for s in test_scenes.split(",") if s),
                      test_sequences=test_sequences, frames=frames, fps=fps, seed=seed,
                      distance_m=tuple(distance_m), body_model=body_model,
                      radar=RadarConfig(doppler_sign=float(doppler_sign), power_noise_db=power_noise_db,
                                        dropout=dropout))
    try:
        r = synthesize(out_root, cfg, overwrite=overwrite)
    except FileExistsError as exc:
        _fail(str(exc))
    click.echo(f"wrote {r['frames']} frames in {r['sequences']} sequences to {r['root']} "
               f"({r['frames_per_second']:.1f} frames/s)")


if __name__ == "__main__":
    main()
