"""The reproduction harness: a fixed-seed synthetic mmBody, DiFF and its ablations, FLOT
and the untrained baselines trained and evaluated under one protocol; Table II- and
Table III-style tables, the cumulative EPE3D plot, the ODE-steps sweep, and the
ground-truth fidelity measured against the synthetic truth.

    python -m pipelines.benchmark --out runs/benchmark --publish pipelines/results

Every number lands in results.json with the machine, device, torch version, configs and
git commit. Resumable: finished trainings are kept.
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import click

#: name -> (config overrides, test-time prior). DiFF variants share the base config.
VARIANTS = {
    "DiFF": ({}, "doppler"),
    "DiFF w/o Doppler prior": ({"prior": "gaussian", "eval_prior": "gaussian"}, "gaussian"),
    "DiFF with MLP": ({"model": {"activation": "mlp"}}, "doppler"),
    "DiFF static conditioning": ({"model": {"conditioning": "static"}}, "doppler"),
    "flot": ({"method": "flot"}, None),
}
ABLATION_ROWS = {"DiFF": "DiFF (full model)", "DiFF w/o Doppler prior": "w/o Doppler prior",
                 "DiFF with MLP": "Using MLP", "DiFF static conditioning": "Static conditioning"}


def _milliflow_section(out: Path, shards: Path, epochs: int | None, seed: int, progress: bool) -> dict:
    """DiFF on the milliFlow format: the oracle radial prior (the paper's Table I) and Gaussian."""
    from diff_model.baselines import NearestTarget, ZeroFlow
    from diff_model.config import load_config
    from diff_model.evaluate import DiFFPredictor, evaluate
    from diff_model.train import CHECKPOINT, load_checkpoint, model_from_checkpoint, train
    from mmflow_data.milliflow import import_milliflow, write_fixture

    raw, mf = out / "milliflow_raw", out / "milliflow_shards"
    if not (mf / "index.json").exists():
        write_fixture(shards, raw, max_points=100, seed=seed)
        import_milliflow(raw, mf, progress=progress)
    preds = {}
    cfg = None
    for prior in ("radial_gt", "gaussian"):
        cfg = load_config("milliflow", epochs=epochs, seed=seed, prior=prior, eval_prior=prior)
        run = out / "runs" / f"milliflow_{prior}"
        ck = run / CHECKPOINT
        if not (ck.exists() and load_checkpoint(ck)["epoch"] >= cfg.epochs):
            click.echo(f"[benchmark] train DiFF on the milliFlow format, prior {prior}")
            train(mf, cfg, run, resume=ck.exists(), progress=progress)
        model, mcfg = model_from_checkpoint(ck)
        p = DiFFPredictor(model, mcfg, prior)
        preds[p.name if prior != "gaussian" else "DiFF (no Doppler: Gaussian start)"] = p
    preds.update({"zero": ZeroFlow(), "nearest": NearestTarget()})
    res = evaluate(preds, mf, "test", progress=progress)
    return {"epochs": cfg.epochs, "methods": {k: v["aggregate"] for k, v in res.items()}}


def _variant_config(base, overrides: dict):
    model = replace(base.model, **overrides.get("model", {}))
    return replace(base, **{k: v for k, v in overrides.items() if k != "model"}, model=model)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), default=Path("runs/benchmark"), show_default=True)
@click.option("--train-subjects", default=16, show_default=True)
@click.option("--test-subjects", default=4, show_default=True, help="Unseen subjects, under test/lab1/.")
@click.option("--frames", default=200, show_default=True, help="Frames per subject.")
@click.option("--epochs", type=int, default=4, show_default=True, help="Epochs of every trained method.")
@click.option("--config", default="cpu", show_default=True, help="Base training config (cpu; paper with --full).")
@click.option("--full", is_flag=True, help="The paper config and its 200 epochs (GPU hours, not CPU).")
@click.option("--sweep-samples", default=200, show_default=True, help="Test samples in the ODE-steps sweep.")
@click.option("--seed", default=2026, show_default=True)
@click.option("--publish", type=click.Path(path_type=Path), default=None,
              help="Also copy the small report (Markdown, PNGs, results.json) here, e.g. pipelines/results.")
@click.option("--no-milliflow", is_flag=True, help="Skip the milliFlow-format section.")
@click.option("--quiet", is_flag=True)
def main(out, train_subjects, test_subjects, frames, epochs, config, full, sweep_samples, seed, publish, no_milliflow,
         quiet):
    """Run the benchmark and write OUT/report.md."""
    report = run_benchmark(out, train_subjects, test_subjects, frames, None if full else epochs,
                           "paper" if full else config, sweep_samples, seed, publish, progress=not quiet,
                           with_milliflow=not no_milliflow)
    click.echo(f"report: {report}")


def run_benchmark(out: Path, train_subjects: int = 16, test_subjects: int = 4, frames: int = 200,
                  epochs: int | None = 4, config: str = "cpu", sweep_samples: int = 200, seed: int = 2026,
                  publish: Path | None = None, progress: bool = True, sweep_steps=(1, 2, 5, 10, 20),
                  with_milliflow: bool = True) -> Path:
    import shutil

    from diff_model.baselines import UNTRAINED
    from diff_model.config import load_config
    from diff_model.evaluate import DiFFPredictor, evaluate, predictor_for
    from diff_model.metrics import table_ii
    from diff_model.train import CHECKPOINT, load_checkpoint, model_from_checkpoint, train
    from mmflow_data.inspect import groundtruth_fidelity
    from mmflow_data.prepare import PrepareConfig, prepare
    from mmflow_data.synth import SynthConfig, synthesize

    from .report import cumulative_epe_plot, machine_info, steps_plot, write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    raw, shards = out / "raw", out / "shards"
    t0 = time.perf_counter()
    log = {}
    scfg = SynthConfig(train_sequences=train_subjects, test_scenes=("lab1",), test_sequences=test_subjects,
                       frames=frames, seed=seed)
    stamp = out / "raw.done"
    if not stamp.exists():
        click.echo("[benchmark] synthesise the dataset")
        log["synth"] = synthesize(raw, scfg, overwrite=True, progress=progress)
        shutil.rmtree(shards, ignore_errors=True)
        stamp.write_text("ok\n")
    click.echo("[benchmark] prepare shards")
    prep = prepare(raw, shards, PrepareConfig(), progress=progress)
    click.echo("[benchmark] ground-truth fidelity against the synthetic truth")
    fidelity = groundtruth_fidelity(raw, max_pairs=300)

    base = load_config(config, epochs=epochs, seed=seed)
    trained, configs, train_logs = {}, {}, {}
    for name, (over, prior) in VARIANTS.items():
        cfg = _variant_config(base, over)
        run = out / "runs" / name.replace(" ", "_").replace("/", "")
        ck = run / CHECKPOINT
        if not (ck.exists() and load_checkpoint(ck)["epoch"] >= cfg.epochs):
            click.echo(f"[benchmark] train {name}")
            t = time.perf_counter()
            train_logs[name] = train(shards, cfg, run, resume=ck.exists(), progress=progress)
            train_logs[name]["train_seconds"] = time.perf_counter() - t
        model, cfg = model_from_checkpoint(ck)
        trained[name] = (model, cfg, prior)
        configs[name] = cfg.to_dict()

    click.echo("[benchmark] evaluate every method on the test split")
    preds = {}
    for name, (model, cfg, prior) in trained.items():
        preds[name] = predictor_for(model, cfg, prior)
    model, cfg, _ = trained["DiFF"]
    oracle = DiFFPredictor(model, cfg, prior="radial_gt")  # reported apart, labelled as an oracle
    preds[oracle.name] = oracle
    preds.update({k: c() for k, c in UNTRAINED.items()})
    results = evaluate(preds, shards, "test", progress=progress)

    click.echo("[benchmark] ODE-steps sweep")
    sweep = {}
    for steps in sweep_steps:
        r = evaluate({"DiFF": DiFFPredictor(model, cfg, "doppler", steps)}, shards, "test", progress=False,
                     max_samples=sweep_samples)
        sweep[str(steps)] = {k: r["DiFF"]["aggregate"][k] for k in ("epe3d_mm", "time_ms", "samples")}

    milliflow = _milliflow_section(out, shards, epochs, seed, progress) if with_milliflow else None

    aggregates = {k: v["aggregate"] for k, v in results.items()}
    honest = {k: v for k, v in aggregates.items() if "oracle" not in k}
    cum = cumulative_epe_plot({k: v for k, v in results.items() if "oracle" not in k}, out / "cumulative_epe.png",
                              "Cumulative per-sample EPE3D, synthetic test subjects")
    sw = steps_plot(sweep, out / "ode_steps.png")
    info = machine_info()
    seconds = time.perf_counter() - t0
    write_json(out / "results.json", {
        "machine": info, "seconds": seconds, "dataset": {"train_subjects": train_subjects, "test_subjects": test_subjects,
                                                         "frames": frames, "seed": seed, "samples": prep["splits"]},
        "configs": configs, "train": train_logs, "methods": aggregates, "ode_steps": sweep,
        "groundtruth_fidelity": fidelity, "milliflow": milliflow})

    best_base = min((v["epe3d_mm"], k) for k, v in honest.items() if not k.startswith("DiFF"))
    diff_epe = honest["DiFF"]["epe3d_mm"]
    verdict = (f"DiFF beats every baseline on EPE3D: {diff_epe:.2f} mm against {best_base[0]:.2f} mm for "
               f"`{best_base[1]}`, the best of the others." if diff_epe < best_base[0] else
               f"**DiFF does not beat every baseline here**: {diff_epe:.2f} mm against {best_base[0]:.2f} mm for "
               f"`{best_base[1]}`. See the notes below.")
    abl = ["| Configuration | EPE3D (mm) ↓ |", "|---|---|"]
    abl += [f"| {label} | {aggregates[k]['epe3d_mm']:.2f} |" for k, label in ABLATION_ROWS.items()]
    fid = ["| solver | mean (mm) | median (mm) | p95 (mm) | worst part (mean mm) |", "|---|---|---|---|---|"]
    for solver, d in fidelity["solvers"].items():
        a = d["all"]
        worst = max(((v["mean"], k) for k, v in d.items() if k != "all"))
        fid.append(f"| {solver} | {a['mean']:.2f} | {a['median']:.2f} | {a['p95']:.2f} | {worst[1]} ({worst[0]:.1f}) |")
    sweep_t = ["| ODE steps | EPE3D (mm) | time (ms per sample) |", "|---|---|---|"]
    sweep_t += [f"| {s} | {v['epe3d_mm']:.2f} | {v['time_ms']:.2f} |" for s, v in sweep.items()]
    epochs_used = base.epochs
    md = [
        "# Benchmark: DiFF and baselines on synthetic mmBody", "",
        f"Made by `python -m pipelines.benchmark --train-subjects {train_subjects} --test-subjects {test_subjects} "
        f"--frames {frames} --epochs {epochs_used} --config {config} --seed {seed}` "
        f"in {seconds / 60:.0f} min on {info['device']} ({info['processor']}, torch {info['torch']}, "
        f"commit {info['git_commit']}). Times are measured on this CPU, not claims about GPUs.", "",
        f"Data: {train_subjects} train and {test_subjects} unseen test subjects, {frames} frames each "
        f"({prep['splits']} samples). Every trained method uses the `{base.name}` config with {epochs_used} epochs, "
        f"batch size {base.batch_size}, N = {base.n_points}. DiFF variants start from the measured Doppler prior "
        "at test time (the w/o-prior ablation from Gaussian noise).", "",
        "## Table II layout", "", table_ii(honest), "", verdict, "",
        "With the ground-truth radial prior at test time (an oracle, for reference only):", "",
        table_ii({oracle.name: aggregates[oracle.name]}), "",
        "## Table III layout (ablations)", "", *abl, "",
        "## Cumulative EPE3D", "", f"![cumulative EPE3D]({cum.name})", "",
        f"## ODE steps (DiFF, first {sweep[str(sweep_steps[0])]['samples']} test samples)", "",
        *sweep_t, "", f"![ODE steps]({sw.name})", "",
        "## Ground-truth fidelity", "",
        f"Error of the annotation itself, |s_i - true displacement| over {fidelity['pairs']} pairs, measured against the "
        "synthetic truth sidecar (real mmBody has no such truth):", "", *fid, "",
    ]
    if milliflow:
        md += ["## Table I layout: milliFlow format", "",
               "The same synthetic pairs written in the milliFlow release format (at most 100 points per cloud, "
               "intensity only, no Doppler), imported with `mmflow import-milliflow` and trained with the `milliflow` "
               f"config ({milliflow['epochs']} epochs). The paper's Table I row uses the radial projection of the "
               "ground truth at test time: an oracle, labelled so. The honest no-Doppler variant starts from noise.", "",
               table_ii(milliflow["methods"], "milliFlow format — rows marked oracle use the oracle radial prior"), ""]
    report = out / "report.md"
    report.write_text("\n".join(md) + "\n")
    click.echo("\n".join(md[7:12]))
    if publish:
        publish = Path(publish)
        publish.mkdir(parents=True, exist_ok=True)
        for f in (report, cum, sw, out / "results.json"):
            shutil.copy2(f, publish / f.name)
    return report


if __name__ == "__main__":
    main()
