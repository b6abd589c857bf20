"""The ``mmflow`` command line: a thin click layer over the library."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import click
from click.core import ParameterSource

from .annotate import CROP_TARGETS, FLOW_RULES, LABEL_RULES, SOLVERS, AnnotateConfig
from .errors import FiniteFloatRange, GuardedGroup, UserError, debug_option
from .export import EXPORT_FORMATS, ExportConfig, parse_partition
from .export import config_default as export_default
from .export import config_help as export_help
from .export import export as export_shards
from .files import OutputFile, check_output_file, real, refuse_overlap
from .inspection import (
    COLOUR_BY,
    VIEWS,
    animate_shard,
    format_part_table,
    part_table,
    plot_frame,
    resolve_sequence,
    shard_label_table,
    view_raw_pair,
    write_ply,
    write_ply_sequence,
)
from .milliflow import import_milliflow
from .mmbody import MmBodyRoot, root_of, validate_sequence
from .prepare import DUPLICATE_FRAME_RULES, SURFACE_SHARE_WARN, PrepareConfig, config_from_dict
from .prepare import prepare as prepare_root
from .shards import ShardDataset, raw_sources, read_attrs, shard_root
from .stats import DOPPLER_CHECK_SPLITS, fidelity_decomposition, groundtruth_fidelity, shard_stats, stats_text
from .stats import doppler_check as fit_doppler
from .synth import SynthConfig, synthesize
from .synth.radar import LOWER_BODY_CAUSES, RadarConfig
from .view import FRAME_RANGE_HELP, write_view

DOPPLER_SIGNS = ("1", "-1")
#: The synthetic data's defaults, which ``mmflow synth``'s options show and start from.
SYNTH = SynthConfig()
#: Synthetic radars: the Arbe-like binned one, or the ideal one (exact hits).
RADAR_KINDS = ("arbe", "ideal")


@click.group(cls=GuardedGroup, context_settings={"help_option_names": ["-h", "--help"]})
@debug_option
def main():
    """mmflow: turn raw mmBody radar recordings into ground-truth human motion flow.

    Typical run: ``mmflow synth RAW`` (or a real download), ``mmflow validate RAW``,
    ``mmflow prepare RAW SHARDS``, then ``mmflow inspect`` / ``mmflow stats``. Errors end
    with one line naming the file at fault and exit status 2.
    """


@main.command()
@click.argument("raw_root", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def validate(raw_root: Path, as_json: bool):
    """Check an mmBody root and count frames, gaps, invalid frames and pairs per sequence."""
    root = MmBodyRoot(raw_root)
    reports = [validate_sequence(s) for s in root]
    if as_json:
        click.echo(json.dumps({"root": str(raw_root), "sequences": reports}, indent=1))
        return
    click.echo(
        f"{'sequence':32s} {'frames':>6s} {'gaps':>4s} {'invalid':>7s} {'pairs':>5s}  radar points min/median/max"
    )
    for r in reports:
        p = r["radar_points"]
        click.echo(
            f"{r['sequence']:32s} {r['frames']:6d} {len(r['gaps']):4d} {len(r['invalid_frames']):7d} "
            f"{r['pairs']:5d}  {p['min']}/{p['median']:.0f}/{p['max']}"
        )
        for e in r["errors"]:
            click.echo(f"    unreadable: {e}")
        for k, names in r["duplicate_frames"].items():
            click.echo(
                f"    frame {k} is named more than once ({', '.join(names)}): prepare refuses it until one "
                "is removed or renamed"
            )
        if r["nonfinite_rows"]:
            bad = r["nonfinite_rows"]
            click.echo(
                f"    {sum(bad.values())} radar rows with NaN or inf in {len(bad)} frames (prepare drops them), "
                f"e.g. frame {next(iter(bad))}"
            )
    total = sum(r["pairs"] for r in reports)
    click.echo(f"{len(reports)} sequences, {total} valid pairs")


@main.command()
@click.argument("out_root", type=click.Path(path_type=Path))
@click.option(
    "--sequences",
    "train_sequences",
    default=SYNTH.train_sequences,
    show_default=True,
    type=click.IntRange(min=0),
    help="Train sequences (one subject each).",
)
@click.option(
    "--test-scenes", default=",".join(SYNTH.test_scenes), show_default=True, help="Comma-separated test scenes."
)
@click.option(
    "--test-sequences",
    default=SYNTH.test_sequences,
    show_default=True,
    type=click.IntRange(min=0),
    help="Sequences per test scene (unseen subjects).",
)
@click.option(
    "--frames", default=SYNTH.frames, show_default=True, type=click.IntRange(min=2), help="Frames per sequence."
)
@click.option(
    "--test-frames",
    default=None,
    type=click.IntRange(min=2),
    help="Frames per test-scene sequence (default: --frames). Test subjects do not depend on the number "
    "of train sequences, so roots that differ only in their training data share their test subjects.",
)
@click.option("--seed", default=SYNTH.seed, show_default=True, help="Random seed; the same seed gives identical files.")
@click.option("--fps", default=SYNTH.fps, show_default=True, help="Frame rate (Hz).")
@click.option(
    "--doppler-sign",
    type=click.Choice(DOPPLER_SIGNS),
    default=f"{RadarConfig.doppler_sign:g}",
    show_default=True,
    help="+1: column 4 is the range rate (receding positive); -1 the opposite.",
)
@click.option(
    "--distance-m",
    nargs=2,
    type=float,
    default=SYNTH.distance_m,
    show_default=True,
    help="Subject distance range from the radar (m).",
)
@click.option("--power-noise-db", default=RadarConfig.power_noise_db, show_default=True, help="Power noise (dB, std).")
@click.option(
    "--dropout",
    default=RadarConfig.dropout,
    show_default=True,
    type=FiniteFloatRange(0, 1),
    help="Probability that a passing cell is dropped.",
)
@click.option(
    "--lower-body",
    type=click.Choice(LOWER_BODY_CAUSES),
    default=RadarConfig.lower_body,
    show_default=True,
    help="Why the lower legs return nothing, as in the real frame: an obstacle closer "
    "than the minimum range (occluded), the beam's lower edge (lobe), or not at all "
    "(visible).",
)
@click.option(
    "--body-model",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="An SMPL-X model file (SMPLX_*.npz) to use instead of the procedural body.",
)
@click.option(
    "--radar",
    "radar_kind",
    type=click.Choice(RADAR_KINDS),
    default="arbe",
    show_default=True,
    help="arbe: returns binned into the real radar's cells; ideal: every ray hit at its exact position "
    "and velocity (measures how much the resolution costs).",
)
@click.option("--overwrite", is_flag=True, help="Replace train/ and test/ of a non-empty OUT_ROOT.")
def synth(out_root, test_scenes, distance_m, doppler_sign, radar_kind, overwrite, **fields):
    """Write a synthetic mmBody root (real raw layout plus a truth/ sidecar) to OUT_ROOT."""

    radar = RadarConfig(
        doppler_sign=float(doppler_sign),
        ideal=radar_kind == "ideal",
        **{f: fields.pop(f) for f in ("power_noise_db", "dropout", "lower_body")},
    )
    cfg = SynthConfig(
        test_scenes=tuple(s for s in test_scenes.split(",") if s), distance_m=tuple(distance_m), radar=radar, **fields
    )  # the remaining options are SynthConfig fields by name
    r = synthesize(out_root, cfg, overwrite=overwrite)
    click.echo(
        f"wrote {r['frames']} frames in {r['sequences']} sequences to {r['root']} "
        f"({r['frames_per_second']:.1f} frames/s)"
    )


#: The ground truth's rules, options of every command that annotates (and of the recipes
#: that prepare shards), one definition each.
FLOW_OPTION = click.option(
    "--flow",
    "flow_rule",
    type=click.Choice(FLOW_RULES),
    default=AnnotateConfig.flow,
    show_default=True,
    help="The flow's rule: the motion of the body surface the return's radar cell saw (needs --body-model), the "
    "part's rigid transform (the paper's), the nearest mesh vertices' motion, or the mesh motion near joints "
    "blending into the rigid one away from them.",
)
LABELS_OPTION = click.option(
    "--labels",
    "label_rule",
    type=click.Choice(LABEL_RULES),
    default=AnnotateConfig.labels,
    show_default=True,
    help="The part label's rule: the body surface the return's radar cell saw (needs --body-model), or the "
    "nearest bone (the paper's). The paper's protocol: --flow rigid --labels bone.",
)


def annotate_options(f):
    """Options shared by every command that annotates raw frames (same names everywhere)."""
    opts = [
        click.option(
            "--radius-m",
            default=AnnotateConfig.radius_m,
            show_default=True,
            help="Crop radius around the skeleton (m).",
        ),
        click.option(
            "--crop-to",
            type=click.Choice(CROP_TARGETS),
            default=AnnotateConfig.crop_to,
            show_default=True,
            help="Measure the crop distance to the bone segments or to the mesh vertices.",
        ),
        click.option(
            "--solver",
            type=click.Choice(SOLVERS),
            default=AnnotateConfig.solver,
            show_default=True,
            help="Per-part SE(3): forward kinematics of the pose, or a rigid fit on the part's vertices.",
        ),
        click.option(
            "--fps", default=PrepareConfig.fps, show_default=True, help="C: frames per second of the measured prior."
        ),
        click.option(
            "--doppler-scale",
            default=PrepareConfig.doppler_scale,
            show_default=True,
            help="alpha of the measured prior.",
        ),
        click.option(
            "--doppler-sign",
            type=click.Choice(DOPPLER_SIGNS),
            default=f"{PrepareConfig.doppler_sign:g}",
            show_default=True,
            help="sigma of the measured prior (run 'mmflow doppler-check' to find it).",
        ),
        click.option("--mesh-flow", is_flag=True, help="Also store the non-rigid flow from the nearest mesh vertices."),
        FLOW_OPTION,
        LABELS_OPTION,
        click.option(
            "--body-model",
            type=click.Path(exists=True, dir_okay=False),
            default=None,
            help="SMPL-X model file: its triangles for the surface rule, its skinning weights to assign "
            "vertices to parts.",
        ),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _prepare_config(opts: dict, split: str = "all") -> PrepareConfig:
    """The PrepareConfig of ``annotate_options``' values."""
    ann = AnnotateConfig(
        radius_m=opts["radius_m"],
        crop_to=opts["crop_to"],
        solver=opts["solver"],
        mesh_flow=opts["mesh_flow"],
        flow=opts["flow_rule"],
        labels=opts["label_rule"],
    )
    return PrepareConfig(
        annotate=ann,
        fps=opts["fps"],
        doppler_scale=opts["doppler_scale"],
        doppler_sign=float(opts["doppler_sign"]),
        split=split,
        body_model=opts["body_model"],
    )


def _shard_config(path: Path, ctx: click.Context, opts: dict):
    """The shard's stored PrepareConfig, with the options given on the command line."""

    cfg = config_from_dict(read_attrs(path).config or {})
    given = {k: v for k, v in opts.items() if ctx.get_parameter_source(k) == ParameterSource.COMMANDLINE}
    ann = {k: given.pop(k) for k in ("radius_m", "crop_to", "solver", "mesh_flow") if k in given}
    for option, name in (("flow_rule", "flow"), ("label_rule", "labels")):
        if option in given:
            ann[name] = given.pop(option)
    if "doppler_sign" in given:
        given["doppler_sign"] = float(given["doppler_sign"])
    return replace(cfg, annotate=replace(cfg.annotate, **ann), **given)


@main.command()
@click.argument("raw_root", type=click.Path(path_type=Path))
@click.argument("out_dir", type=click.Path(path_type=Path))
@annotate_options
@click.option(
    "--split",
    default=PrepareConfig.split,
    show_default=True,
    help="'all' (folder splits), 'paper' (train 0-5,7-16 / test 6,17-19) or a JSON file {sequence: split}.",
)
@click.option(
    "--workers", default=1, show_default=True, type=click.IntRange(min=1), help="Sequences processed in parallel."
)
@click.option(
    "--duplicate-frames",
    type=click.Choice(DUPLICATE_FRAME_RULES),
    default="refuse",
    show_default=True,
    help="A frame named twice (frame_1 and frame_01): refuse the run, or read the unpadded name.",
)
def prepare(raw_root, out_dir, split, workers, duplicate_frames, **opts):
    """Annotate RAW_ROOT and write HDF5 shards to OUT_DIR (resumable; complete shards are kept)."""

    cfg = _prepare_config(opts, split)
    s = prepare_root(raw_root, out_dir, cfg, workers=workers, duplicate_frames=duplicate_frames)
    click.echo(
        f"{'sequence':32s} {'split':6s} {'frames':>6s} {'pairs':>5s} {'skipped':>7s} {'empty':>5s}  points "
        "min/median/max"
    )
    for q in s["sequences"]:
        p = q["points"]
        click.echo(
            f"{q['sequence']:32s} {q['split']:6s} {q['frames']:6d} {q['pairs']:5d} {len(q['skipped']):7d} "
            f"{q['empty']:5d}  {p['min']}/{p['median']:.0f}/{p['max']}"
        )
        for k, why in list(q["skipped"].items())[:5]:
            click.echo(f"    skipped frame {k}: {why}")
        for k, why in list(q.get("skipped_pairs", {}).items())[:5]:
            click.echo(f"    skipped pair of frame {k}: {why}")
        if q.get("no_shard"):
            click.echo(f"    no shard written: {q['no_shard']}")
        if q.get("nonfinite_rows_dropped"):
            click.echo(f"    dropped {q['nonfinite_rows_dropped']} radar rows with NaN or inf")
        share = q.get("surface_share")
        if share is not None and share < SURFACE_SHARE_WARN:
            click.echo(
                f"    warning: only {share * 100:.0f} % of the returns' cells saw a surface moving as their Doppler "
                "says (the rest keep the rigid rule); check --doppler-sign and --fps with 'mmflow doppler-check'"
            )
    if s["resumed"]:
        click.echo(f"kept {len(s['resumed'])} complete shards from an earlier run")
    for seq_id in s.get("dropped_from_index", ()):
        click.echo(f"removed the earlier shard of {seq_id} from the folder and the index: it yields none now")
    for seq_id, why in s["redone"].items():
        click.echo(f"redid the shard of {seq_id}: {why}")
    click.echo(
        f"{s['pairs_written']} pairs in {s['seconds']:.1f} s ({s['pairs_per_second']:.0f} pairs/s); "
        f"samples per split: {s['splits']}; index: {Path(s['out_dir']) / 'index.json'}"
    )


@main.command()
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option("--frame", "k", type=click.IntRange(min=0), default=None, help="Frame K of the pair (K, K+1).")
@click.option("--sequence", default=None, help="Sequence id when PATH is a raw root (default: the first).")
@annotate_options
@click.option(
    "--plot", type=click.Path(path_type=Path), default=None, help="Write three views and a flow histogram (PNG)."
)
@click.option(
    "--ply", type=click.Path(path_type=Path), default=None, help="Write the coloured cloud and the flow line set."
)
@click.option(
    "--animate",
    type=click.Path(path_type=Path),
    default=None,
    help="SHARD.h5 only: render the sequence, one frame per pair, as a GIF (or MP4 with ffmpeg).",
)
@click.option("--frames", "frame_range", default=None, help="With --animate/--ply-sequence: frames A:B (B excluded).")
@click.option(
    "--view",
    type=click.Choice(tuple(VIEWS)),
    default="front",
    show_default=True,
    help="With --animate: the orthographic view.",
)
@click.option(
    "--ply-sequence",
    type=click.Path(path_type=Path),
    default=None,
    help="SHARD.h5 only: one PLY cloud and one flow line set per pair into this folder.",
)
@click.option(
    "--colour-by",
    type=click.Choice(COLOUR_BY),
    default="part",
    show_default=True,
    help="With --plot: colour the returns by part, or by how far their ground truth can be trusted "
    "(gt_error_bound_m: the bound on its error; label_margin_m: how near another part's label is).",
)
@click.pass_context
def inspect(ctx, path, k, sequence, frame_range, view, colour_by, **opts):
    """Per-part transforms of one pair from a raw root, a sequence folder or a shard (.h5).
    For a shard, the pair is annotated with the shard's own configuration; options given
    on the command line override it. With --animate or --ply-sequence, the whole sequence
    of a shard is rendered (and --frame is not needed)."""
    plot, ply, animate, ply_sequence = (opts.pop(o) for o in ("plot", "ply", "animate", "ply_sequence"))
    inputs = inspect_inputs(path)
    for option, out, suffixes in (
        ("--plot", plot, (".png",)),
        ("--ply", ply, (".ply",)),
        ("--animate", animate, (".gif", ".mp4")),
    ):
        if out is not None:
            check_output_file(out, inputs, suffixes, option)
    if ply_sequence is not None:
        refuse_overlap(real(ply_sequence), [real(p) for p in inputs])
    if animate or ply_sequence:
        if Path(path).suffix != ".h5":
            raise click.UsageError("--animate and --ply-sequence render a shard: pass SHARD.h5")
        if animate:
            click.echo(f"animation: {animate_shard(path, animate, frame_range, view)}")
        if ply_sequence:
            click.echo(f"{len(write_ply_sequence(path, ply_sequence, frame_range))} PLY frames in {ply_sequence}")
        return
    if k is None:
        raise click.UsageError("--frame is required (except with --animate or --ply-sequence)")
    cfg = _prepare_config(opts)
    if Path(path).suffix == ".h5":
        if read_attrs(path).source_format != "mmbody":  # nothing raw to re-annotate: the shard itself
            click.echo(f"{path} frame {k} (no raw source; labels as the source names them)")
            click.echo(shard_label_table(path, k))
            return
        cfg = _shard_config(path, ctx, opts)
    seq = resolve_sequence(path, sequence)
    view = view_raw_pair(seq, k, cfg)
    click.echo(f"{seq.seq_id} pair ({k}, {k + 1}): {len(view.record['points'])} points, solver {cfg.annotate.solver}")
    click.echo(format_part_table(part_table(view, cfg.annotate.solver, cfg.fps), cfg.annotate.solver))
    if plot:
        click.echo(f"plot: {plot_frame(view, plot, colour_by=colour_by)}")
    if ply:
        a, b = write_ply(view, ply)
        click.echo(f"ply: {a} and {b}")


@main.command()
@click.argument("shard", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), required=True, help="The page to write (.html).")
@click.option("--frames", "frame_range", default=None, help=f"Only these frames: {FRAME_RANGE_HELP}")
@click.option(
    "--predictions",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="A predictions file from 'diff-model predict' made on this shard: its flow as a layer and an error colour.",
)
@click.option("--overwrite", is_flag=True, help="Replace an existing page.")
def view(shard, out, frame_range, predictions, overwrite):
    """Write an interactive page of one shard's sequence: returns coloured by part, flow, bound,
    margin or prediction error; flow arrows; skeleton; per-part transforms. It opens from disk in
    any browser, offline (nothing is fetched: script and data are embedded)."""
    inputs = inspect_inputs(shard) + ([predictions] if predictions is not None else [])
    out = check_output_file(out, inputs, (".html",), "--out")
    with OutputFile(out, command="mmflow view"):
        if out.exists() and not overwrite:
            raise UserError(f"{out}: already exists; pass --overwrite to replace it")
        data = write_view(shard, out, frame_range, predictions)
    size_mb = out.stat().st_size / 1e6
    click.echo(f"wrote {out}: {len(data['frames'])} frames of {data['sequence']}, {size_mb:.1f} MB")


def inspect_inputs(path: Path) -> list[Path]:
    """What ``inspect PATH`` reads: PATH, and for a shard its shard folder and raw source."""

    inputs = [Path(path)]
    if Path(path).suffix == ".h5":
        inputs += [p for p in (shard_root(path),) if p is not None]
        inputs += raw_sources(read_attrs(path))
    return inputs


@main.command()
@click.argument("out_dir", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON.")
@click.option(
    "--fidelity-pairs",
    default=100,
    show_default=True,
    type=click.IntRange(min=0),
    help="Pairs re-annotated with both solvers for the ground-truth fidelity (synthetic truth only; 0: off).",
)
def stats(out_dir, as_json, fidelity_pairs):
    """Samples per split, points, flow magnitude, points per part, and ground-truth fidelity."""

    st = shard_stats(out_dir)
    if fidelity_pairs and "groundtruth_error_mm" in st:
        ds = ShardDataset(out_dir)
        a = ds.attrs()
        src_root = root_of(a.source_path, a.sequence, ds.out_dir / ds.samples[0]["file"])
        cfg = config_from_dict(a.config or {})  # the rules the shards were made with
        st["fidelity"] = groundtruth_fidelity(src_root, cfg, max_pairs=fidelity_pairs)
        st["decomposition"] = fidelity_decomposition(src_root, cfg, max_pairs=fidelity_pairs)
    if as_json:
        click.echo(json.dumps(st, indent=1))
        return
    click.echo(stats_text(st))


@main.command("doppler-check")
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@annotate_options
@click.option(
    "--max-pairs", default=200, show_default=True, type=click.IntRange(min=1), help="Pairs sampled for the fit."
)
@click.option(
    "--split",
    type=click.Choice(DOPPLER_CHECK_SPLITS),
    default="train",
    show_default=True,
    help="Fit on this split only: the default keeps the test split out of the protocol.",
)
def doppler_check(path, max_pairs, split, **opts):
    """Fit measured Doppler against ground-truth radial motion (RAW_ROOT or SHARD_DIR):
    sign, effective frame rate, slope, correlation, residual. A weak fit recommends nothing."""

    cfg = _prepare_config(opts)
    fit = fit_doppler(path, cfg, max_pairs, split)
    click.echo(
        f"points {fit.n_points}: sign {fit.sign:+d}, effective C {fit.effective_fps:.2f} frames/s, "
        f"slope vs configuration {fit.slope_vs_config:.3f}, correlation {fit.correlation:.3f}, "
        f"residual {fit.residual_mm:.2f} mm"
    )
    if not fit.trusted:
        click.echo(f"the fit is too weak to recommend anything: {fit.weak}")
        return
    for w in fit.warnings:
        click.echo(f"warning: {w}")
    if not fit.warnings:
        click.echo(f"the data agree with the configuration (sign {cfg.doppler_sign:+g}, C = {cfg.fps:g})")


@main.command()
@click.argument("out_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("dest", type=click.Path(path_type=Path))
@click.option(
    "--format",
    "fmt",
    type=click.Choice(EXPORT_FORMATS),
    default=export_default("fmt"),
    show_default=True,
    help="diff-json: the DiFF authors' trainer (root DEST); opensceneflow: OpenSceneFlow's HDF5Dataset "
    "(directory DEST/<partition>); milliflow: milliFlow's release layout (root DEST).",
)
@click.option("--overwrite", is_flag=True, default=export_default("overwrite"), help=export_help("overwrite") + ".")
@click.option(
    "--keep-invalid", is_flag=True, default=export_default("keep_invalid"), help=export_help("keep_invalid") + "."
)
@click.option(
    "--partition",
    "partitions",
    multiple=True,
    metavar="SPLIT=NAME",
    help="Write partition SPLIT (train, val, test) to folder NAME, e.g. test=val for OpenSceneFlow's "
    "eval.py; repeatable.",
)
@click.option(
    "--val-fraction",
    type=FiniteFloatRange(0, 1),
    default=export_default("val_fraction"),
    show_default=True,
    help=export_help("val_fraction") + ".",
)
@click.option(
    "--val-seed", type=int, default=export_default("val_seed"), show_default=True, help=export_help("val_seed") + "."
)
@click.option(
    "--from-shards", is_flag=True, default=export_default("from_shards"), help=export_help("from_shards") + "."
)
def export(out_dir, dest, partitions, **fields):
    """Export the shards of OUT_DIR to another project's format, as its own loader and scripts
    read it: partitions train, val (held out from train unless the shards have one) and
    test, with manifest.json and README.md in DEST."""

    cfg = ExportConfig(partitions=tuple(parse_partition(p) for p in partitions), **fields)  # fields by name
    m = export_shards(out_dir, dest, cfg)
    for note in m["notes"]:
        click.echo(f"note: {note}")
    parts = ", ".join(f"{p} {e['samples']}" for p, e in m["partitions"].items())
    left = m["left_out"]["points_without_valid_ground_truth"]
    left = f"; {left} points without valid ground truth left out" if left else ""
    click.echo(
        f"wrote {sum(e['samples'] for e in m['partitions'].values())} samples ({parts}) to {dest} as "
        f"{cfg.fmt}{left}; manifest: {Path(dest) / 'manifest.json'}"
    )


@main.command("import-milliflow")
@click.argument("root", type=click.Path(path_type=Path))
@click.argument("out_dir", type=click.Path(path_type=Path))
def import_milliflow_cmd(root, out_dir):
    """Import a milliFlow release (ROOT/{train,val,test}/<person>/<clip>/*.json) into shards
    (resumable; no Doppler: prior_radial is derived from the ground truth)."""

    s = import_milliflow(root, out_dir)
    for c in s["clips"]:
        click.echo(f"{c['split']:5s} {c['sequence']:32s} {c['samples']:5d} samples, {len(c['skipped'])} skipped")
        for name, why in list(c["skipped"].items())[:5]:
            click.echo(f"    skipped {why}")
    if s["resumed"]:
        click.echo(f"kept {len(s['resumed'])} complete shards from an earlier run")
    click.echo(f"samples per split: {s['splits']}; index: {Path(s['out_dir']) / 'index.json'}")


if __name__ == "__main__":
    main()
