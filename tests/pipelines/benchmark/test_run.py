"""The benchmark end to end on a tiny plan: its tables, its extension on the same pairs, its
variants and its refusals."""

import json
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from diff_model.config import ANNOTATED_FLOW, PART_MEAN_FLOW
from mmflow_data.errors import UserError
from pipelines.benchmark import extend
from pipelines.benchmark import plan as benchmark_plan
from pipelines.benchmark import score as benchmark_score
from pipelines.benchmark.cli import main
from pipelines.benchmark.plan import RIGID_RIDGES_M2, VARIANTS, BenchmarkPlan
from pipelines.benchmark.run import extend_benchmark, run_benchmark
from pipelines.report_blocks import ci
from tests.conftest import assert_rerenders

#: The smallest benchmark that runs every section: 2 train subjects, 1 test subject of 4 frames.
#: The default (surface) rule's median error against the truth (mm) on TINY_BENCHMARK's
#: root, as measured: a regression of 1.5x fails (the rigid rule's, 0.760 mm, is one of 7x).
TINY_FIDELITY_MEDIAN_MM = 0.102


TINY_BENCHMARK = BenchmarkPlan(
    train_subjects=2,
    test_subjects=1,
    frames=5,
    test_frames=4,
    epochs=1,
    config="tiny",
    sweep_samples=3,
    sweep_steps=(1, 2),
    diff_seeds=2,
    # a window and a schedule variant left out for the suite's time (their names: test_..._named_apart)
    variants=tuple(
        v
        for v in VARIANTS
        if v
        not in (
            "DiFF-T centred 16 frames",
            "DiFF-T causal 24 epochs",
            "DiFF-T centred 16 frames learned track",
            "DiFF-T causal 24 epochs learned track",
        )
    ),
)


@pytest.mark.slow
def test_benchmark_tiny(tmp_path):
    pub = tmp_path / "published"
    note = "Since the previous report: *nothing* changed."
    report = run_benchmark(tmp_path / "bench", TINY_BENCHMARK, pub, progress=False, changes_note=note)
    text = report.read_text()
    assert f"\n\n{note}\n\n" in text  # the note as its own paragraph, kept in results.json
    # the full model's second seed gives the spread the ablations are judged by, outside Table II
    res = json.loads((pub / "results.json").read_text())
    full = [res["methods"][k]["epe3d_mm"] for k in ("DiFF", "DiFF seed 2027")]
    said = f"2 seed(s): {full[0]:.2f}, {full[1]:.2f}; mean {sum(full) / 2:.2f}, spread {abs(full[0] - full[1]):.2f}"
    assert said in text
    assert "| DiFF seed 2027 |" not in text and "beyond the seed spread" in text
    assert res["dataset"]["samples"]["test"] == 3 and res["dataset"]["samples"]["val"] == 3  # 4 frames: 3 pairs
    # every row has a stable id that its label is found by
    assert {r["label"] for r in res["rows"].values()} == set(res["methods"])
    assert res["rows"]["diff/oracle=radial_gt"]["label"] == res["oracle_name"]
    assert res["rows"]["diff-t-causal/start"]["start_only"] and "part-track/causal-8/oracle=labels" in res["rows"]
    iv = res["intervals"]["methods"]["DiFF"]
    assert iv["ratio_to_prior"]["value"] == pytest.approx(
        res["methods"]["DiFF"]["epe3d_mm"] / res["methods"]["doppler"]["epe3d_mm"]
    )
    assert "95 % intervals over the 1 test subjects" in text and "| test/lab1/sequence_0 | 3 |" in text
    assert [r["epoch"] for r in res["curve_intervals"]["DiFF"]] == [1]  # measured on the validation subjects
    assert len(res["per_pair"]["pairs"]) == 3 and set(res["per_pair"]["methods"]) == set(res["methods"])
    assert_rerenders(pub / "results.json", pub / "report.md", text)
    assert "DiFF / Doppler prior on EPE3D: **" in text and "zero flow (" in text  # their words: the test below
    for row in (
        "DiFF w/o Doppler prior",
        "DiFF with MLP",
        "DiFF static conditioning",
        "flot",
        "oracle radial prior",
        "Table III",
        "Ground-truth fidelity",
        "kabsch",
        "Table I layout",
    ):
        assert row in text
    assert set(res["ode_steps"]) == {"1", "2"} and res["machine"]["torch"]
    for name, m in res["methods"].items():
        if "oracle" not in name and "seed" not in name:
            assert f"| {name} | {m['epe3d_mm']:.2f} |" in text
    assert res["ode_steps"]["2"]["samples"] == 3
    # every row against the truth too, on the same returns: the annotation's own error is its row's there
    annotated = res["methods"][ANNOTATED_FLOW]
    assert (
        annotated["epe3d_mm"] == 0.0
        and 0 < annotated["vs_truth"]["epe3d_mm"] < res["methods"]["zero"]["vs_truth"]["epe3d_mm"]
    )
    assert "## Against the true motion" in text and f"| {ANNOTATED_FLOW} | 0.00 |" in text
    median = res["groundtruth_fidelity"]["solvers"]["kinematic"]["all"]["median"]
    assert TINY_FIDELITY_MEDIAN_MM / 1.5 <= median <= 1.5 * TINY_FIDELITY_MEDIAN_MM, median
    assert (pub / "cumulative_epe.png").exists() and (pub / "ode_steps.png").exists()
    check_temporal_sections(res, text, pub)
    # resumed, it keeps its trainings and counts the time of both invocations
    run_benchmark(
        tmp_path / "bench", replace(TINY_BENCHMARK, sweep_steps=(1,), with_milliflow=False), pub, progress=False
    )
    again = json.loads((pub / "results.json").read_text())
    assert again["invocations"] == 2 and again["train"] == {}
    assert "changes_note" not in again and note not in (pub / "report.md").read_text()  # none given this time
    assert again["seconds_total"] == pytest.approx(res["seconds_total"] + again["seconds"])
    assert f"in {again['seconds_total'] / 60:.0f} min over 2 invocation(s)" in (pub / "report.md").read_text()


@pytest.mark.slow
def test_extend_adds_rows_on_the_same_pairs_and_refuses_other_data(tmp_path, monkeypatch):
    two_frame = replace(TINY_BENCHMARK, variants=("DiFF",), diff_seeds=1, sweep_steps=(1,), with_milliflow=False)
    published = tmp_path / "published"
    run_benchmark(tmp_path / "bench", two_frame, published, progress=False)
    before = json.loads((published / "results.json").read_text())
    added = replace(two_frame, variants=("DiFF-T causal",))
    report = extend_benchmark(tmp_path / "more", added, published / "results.json", progress=False)
    res, text = json.loads((tmp_path / "more" / "results.json").read_text()), report.read_text()
    assert res["per_pair"]["pairs"] == before["per_pair"]["pairs"]
    for name in before["methods"]:  # the published rows, their numbers and their columns kept
        assert res["methods"][name]["epe3d_mm"] == before["methods"][name]["epe3d_mm"]
        assert res["per_pair"]["methods"][name] == before["per_pair"]["methods"][name]
    assert "DiFF-T, causal 8 frames" in res["methods"] and "DiFF-T, causal 8 frames" in res["segmentation"]
    assert res["rows"]["diff-t-causal"]["label"] == "DiFF-T, causal 8 frames" and "diff" in res["rows"]
    assert set(res["learning_curves"]) == {"DiFF", "DiFF-T causal"} and res["invocations"] == 2
    assert "Rows of DiFF-T causal added by `python -m pipelines.benchmark" in text and "--extend" in text
    assert "## Temporal DiFF" in text
    # the sampler's end time on the validation subjects, from the track start alone (0) to S_1
    curve = res["ode_end_times"]["DiFF-T causal"]
    assert [c["end_time"] for c in curve] == [0.0, 0.25, 0.5, 0.75, 1.0] and res["ode_end_times"]["split"] == "val"
    assert "### Where the sampler stops (ODE end time)" in text
    assert curve[0]["over_start"] is None and len(curve[-1]["over_start"]["ci95"]) == 2  # paired with its start
    assert f"| t = 1 ÷ track start [paired 95 %] | {curve[-1]['over_start']['value']:.2f} [" in text
    # an eval-only variant reuses its source's run: one training, a row of its own beside its track
    stopped = "DiFF-T causal t_end 0.5"  # a --variants name: no commas
    monkeypatch.setitem(benchmark_plan.EVAL_VARIANTS, stopped, ("DiFF-T causal", {"ode_end_time": 0.5}))
    whole = res["methods"]["DiFF-T, causal 8 frames"]["epe3d_mm"]
    extend_benchmark(tmp_path / "more", replace(added, variants=(stopped,)), published / "results.json", progress=False)
    res = json.loads((tmp_path / "more" / "results.json").read_text())
    assert sorted(p.name for p in (tmp_path / "more" / "runs").iterdir()) == ["DiFF-T_causal"]
    assert res["configs"][stopped]["ode_end_time"] == 0.5 and "DiFF-T causal" not in res["ode_end_times"]
    assert res["methods"]["DiFF-T, causal 8 frames, ODE to t = 0.5"]["epe3d_mm"] != whole
    text = (tmp_path / "more" / "report.md").read_text()
    assert "| DiFF-T, causal 8 frames, ODE to t = 0.5 | its own track start |" in text
    # published with a note on what changed: rendered again, nothing scored
    (tmp_path / "note.md").write_text("Since the previous report: *the temporal rows*.\n")
    args = ["--out", str(tmp_path / "more"), "--render-only", "--changes-note", str(tmp_path / "note.md")]
    r = CliRunner().invoke(main, [*args, "--publish", str(tmp_path / "pub2")])
    assert r.exit_code == 0, r.output
    assert "\n\nSince the previous report: *the temporal rows*.\n\n" in (tmp_path / "pub2" / "report.md").read_text()
    # other data, or other pairs' errors, are refused in one line naming the published file
    with pytest.raises(UserError, match="made on other data"):
        extend_benchmark(tmp_path / "other", replace(added, seed=7), published / "results.json", progress=False)
    before["per_pair"]["methods"]["doppler"]["epe3d_mm"][0] += 0.01
    tampered = tmp_path / "tampered.json"
    tampered.write_text(json.dumps(before))
    with pytest.raises(UserError, match="score 1 of its 3 test pairs otherwise than published"):
        extend_benchmark(tmp_path / "more", added, tampered, progress=False)
    # a pair or two whose points changed are left out of every row, old and new, and listed
    monkeypatch.setattr(extend, "MAX_CHANGED_PAIRS_SHARE", 0.5)
    report = extend_benchmark(tmp_path / "more", added, tampered, progress=False)
    res = json.loads((tmp_path / "more" / "results.json").read_text())
    assert res["per_pair"]["pairs"] == before["per_pair"]["pairs"][1:]
    assert all(m["samples"] == 2 for m in res["methods"].values())
    kept = before["per_pair"]["methods"]["DiFF"]["epe3d_mm"][1:]
    assert res["methods"]["DiFF"]["epe3d_mm"] == pytest.approx(sum(kept) / 2, abs=1e-5)
    first = before["per_pair"]["pairs"][0]
    assert f"on all but 1 pairs, whose points changed since the published run: {first[0]} K = {first[1]}" in (
        report.read_text()
    )
    # extended again, the pair the first extension left out stays out: the rows are on the same 2 pairs
    once = tmp_path / "once.json"
    once.write_text(json.dumps(res))
    extend_benchmark(tmp_path / "more", added, once, progress=False)
    res = json.loads((tmp_path / "more" / "results.json").read_text())
    assert res["per_pair"]["pairs"] == before["per_pair"]["pairs"][1:] and res["extensions"][-1]["left_out_pairs"] == []
    assert res["methods"]["DiFF"]["epe3d_mm"] == pytest.approx(sum(kept) / 2, abs=1e-5)
    # with no variants an extension trains nothing and adds the oracle row the published run lacked
    lacking = json.loads((published / "results.json").read_text())
    for section in (lacking["methods"], lacking["per_pair"]["methods"]):
        section.pop(PART_MEAN_FLOW)
    (tmp_path / "lacking.json").write_text(json.dumps(lacking))
    runs = sorted(p.name for p in (tmp_path / "more" / "runs").iterdir())  # the folder's data, made once, reused
    report = extend_benchmark(tmp_path / "more", replace(two_frame, variants=()), tmp_path / "lacking.json")
    res = json.loads((tmp_path / "more" / "results.json").read_text())
    assert res["methods"][PART_MEAN_FLOW]["epe3d_mm"] == before["methods"][PART_MEAN_FLOW]["epe3d_mm"]
    assert res["extensions"][-1]["variants"] == [PART_MEAN_FLOW] and res["train"] == lacking["train"]
    assert sorted(p.name for p in (tmp_path / "more" / "runs").iterdir()) == runs  # nothing trained
    assert "per-part mean annotated flow (the bound)" in report.read_text()
    # the command line: DiFF is the published run's, and the published file is never an output
    for args, words in (
        (["--variants", "DiFF,DiFF-T causal"], "name only the variants to add"),
        (["--variants", "DiFF-T causal", "--publish", str(published)], "holds the input"),
    ):
        r = CliRunner().invoke(main, ["--out", str(tmp_path / "x"), "--extend", str(published / "results.json"), *args])
        assert r.exit_code != 0 and words in r.output, r.output


def check_temporal_sections(res: dict, text: str, pub) -> None:
    """The tiny benchmark's temporal rows, spread and window curve."""
    # the temporal rows: each DiFF-T beside its track start and the oracle track, on the same pairs
    temporal = [n for n in res["methods"] if n.startswith(("DiFF-T", "part track"))]
    assert len(temporal) == 8 and all(res["methods"][n]["samples"] == 3 for n in temporal)
    assert set(res["ode_end_times"]) == {"split", "DiFF-T causal", "DiFF-T centred"}
    assert "## Temporal DiFF" in text and "[oracle: ground-truth part labels]" in text
    assert sum("future frames" in n for n in temporal) == 4 and set(res["segmentation"]) <= set(temporal)
    # DiFF-T from the track on the annotation's labels: one oracle row per model, in the oracle table only
    oracle_t = [n for n in temporal if n.startswith("DiFF-T") and n.endswith("[oracle: ground-truth part labels]")]
    assert len(oracle_t) == 2 and "and DiFF-T run from that track:" in text
    oracle_table = text[text.index("and DiFF-T run from that track:") :].split("## Table III")[0]
    assert all(f"| {n} |" in oracle_table for n in oracle_t)
    assert "| DiFF-T, causal 8 frames | the two-frame DiFF |" in text and "| its own track start |" in text
    assert "### Part labels" in text and "| DiFF-T, causal 8 frames" in text and (pub / "part_confusion.png").exists()
    seg = next(iter(res["segmentation"].values()))
    assert np.asarray(seg["confusion"]).sum() == seg["points"] and set(seg["error_split"]) >= {"neighbour", "mirror"}
    # the spread: the K-sample means, and a calibration scale fitted on the validation subjects
    assert [r for r in res["spread"]["rows"]] == ["K=1", "K=4", "K=16", "calibrated"]
    assert "## DiFF's spread over several starts" in text and (pub / "reliability.png").exists()
    for k in (4, 16):  # each K-sample mean against one sample, with its paired interval over test subjects
        r = res["spread"]["rows"][f"K={k}"]["ratio_to_one"]
        assert r["value"] == pytest.approx(
            res["spread"]["rows"][f"K={k}"]["epe3d_mm"] / res["spread"]["rows"]["K=1"]["epe3d_mm"]
        )
        assert f"| {k} | {res['spread']['rows'][f'K={k}']['epe3d_mm']:.2f} | {ci(r, 3)} |" in text
    assert "ratio_to_one" not in res["spread"]["rows"]["K=1"]
    scale = res["flot_output_scale"]  # FLOT's output scale, with its paired interval
    lo, hi = scale["ci95"]
    assert lo * (1 - 1e-9) <= scale["value"] <= hi * (1 + 1e-9)
    assert f"is {ci(scale)}x the ground truth's" in text
    # the oracle track's window curve per protocol, on the validation subjects
    assert [r["frames"] for r in res["track_windows"]["causal"]] == [4, 6, 8, 10, 12]
    assert res["track_windows"]["split"] == "val" and "The part track's window (oracle labels)" in text
    # each part's rotation from the Doppler: an oracle row beside the plain track, and per ridge on validation pairs
    assert "| rigid part track, causal 8 frames |" in text
    rigid = res["rigid_track"]
    assert [r["ridge_m2"] for r in rigid["centred"]["ridges"]] == list(RIGID_RIDGES_M2)
    assert rigid["split"] == "val" and "### Each part's rotation from the Doppler (oracle labels)" in text
    assert f"| no rotation (the part track) | {rigid['causal']['translation']['ratio_to_prior']:.3f} |" in text


def test_a_temporal_variant_on_its_own_schedule_is_named_apart():
    from diff_model.config import load_config
    from diff_model.model.temporal import TemporalDiFF

    cfg = load_config("tiny-t-causal")
    longer = replace(cfg, epochs=24)
    model = TemporalDiFF(cfg.model)
    trained = {"DiFF-T causal": (model, cfg, "doppler"), "DiFF-T causal 24 epochs": (model, longer, "doppler")}
    names = set(benchmark_score.temporal_predictors(trained))
    for tag in ("", ", 24 epochs"):
        assert f"DiFF-T, causal 8 frames{tag}" in names
        assert f"part track with predicted labels (no flow network), causal 8 frames{tag}" in names
    assert "DiFF-T, causal 8 frames, 24 epochs [oracle: ground-truth part labels]" in names
    assert "rigid part track, causal 8 frames [oracle: ground-truth part labels]" in names
    assert (
        len(names) == 8
    )  # the hand-built oracle tracks (plain and rigid), on the annotation's labels, are one for both


def test_a_learned_track_variant_is_named_apart_from_the_same_windows_model():
    from diff_model.config import HAND_BUILT_TRACK, TEMPORAL_TRACK_HIDDEN, from_dict, load_config
    from diff_model.model.temporal import TemporalDiFF

    name = "DiFF-T centred 16 frames learned track"
    overrides, _ = VARIANTS[name]
    cfg = load_config("tiny-t-centred-16")  # the named config: the variant's learned track on the tiny window
    assert cfg.model.track_head == overrides["model"]["track_head"] == TEMPORAL_TRACK_HIDDEN and cfg.track_weight > 0
    plain = from_dict({"name": "tiny-t-centred-16", **HAND_BUILT_TRACK})
    stop = {"ode_end_time": benchmark_plan.EARLY_STOP_END_TIME}  # as the eval-only variants score them
    cfg, plain = replace(cfg, **stop), replace(plain, **stop)
    trained = {
        "DiFF-T centred 16 frames": (TemporalDiFF(plain.model), plain, "doppler"),
        name: (TemporalDiFF(cfg.model), cfg, "doppler"),
    }
    names = set(benchmark_score.temporal_predictors(trained))
    window = "centred 16 frames (uses 7 future frames, 233 ms)"
    for tag in ("", ", learned track"):
        assert f"DiFF-T, {window}{tag}, ODE to t = 0.25" in names
        assert f"part track with predicted labels (no flow network), {window}{tag}" in names
    assert benchmark_plan.schedule_tag(f"{name} t_end 0.25") == ", learned track"
    causal = "DiFF-T causal 24 epochs learned track"  # the online one, on the long causal schedule
    assert benchmark_plan.schedule_tag(causal) == ", 24 epochs, learned track"
    assert VARIANTS[causal][0]["sigma"] == overrides["sigma"] == VARIANTS["DiFF-T causal"][0]["sigma"] == 0.003


def test_a_full_run_keeps_a_named_eval_only_variant_with_its_sources_overrides():
    stopped = next(iter(benchmark_plan.EVAL_VARIANTS))
    source = benchmark_plan.EVAL_VARIANTS[stopped][0]
    plan = benchmark_plan.training_plan(("DiFF", stopped), diff_seeds=1, seed=0)
    assert list(plan) == ["DiFF", stopped] and plan[stopped] == VARIANTS[source]
    assert stopped in BenchmarkPlan().variants  # a default run makes the published eval-only rows too


def test_benchmark_refuses_an_unknown_variant(tmp_path):

    r = CliRunner().invoke(main, ["--out", str(tmp_path / "b"), "--variants", "DiFF,nope"])
    assert r.exit_code != 0 and "nope" in r.output and not (tmp_path / "b").exists()


def test_benchmark_refuses_a_changes_note_inside_its_outputs(tmp_path):
    out, pub = tmp_path / "b", tmp_path / "pub"
    for note, extra in ((out / "note.md", []), (pub / "n.md", ["--publish", str(pub)])):
        note.parent.mkdir(exist_ok=True)
        note.write_text("what changed")
        r = CliRunner().invoke(main, ["--out", str(out), "--changes-note", str(note), *extra])
        assert r.exit_code != 0 and "refusing to write into a folder that holds the input" in r.output
        assert str(note.resolve()) in r.output and "Traceback" not in r.output
    assert sorted(p.name for p in out.iterdir()) == ["note.md"]  # nothing written
    (tmp_path / "bad.md").write_bytes(b"\xff\xfe not text")
    r = CliRunner().invoke(main, ["--out", str(tmp_path / "c"), "--changes-note", str(tmp_path / "bad.md")])
    assert r.exit_code != 0 and "bad.md: cannot read the note as UTF-8 text" in r.output


def test_the_learned_track_variants_are_the_named_temporal_configs_and_the_others_hand_built():
    from diff_model.config import CONFIGS

    for name, (config, epochs) in {
        "DiFF-T centred 16 frames learned track": ("cpu-t-centred-16", 12),
        "DiFF-T causal 24 epochs learned track": ("cpu-t-causal", 24),
    }.items():
        variant = benchmark_plan.variant_config(CONFIGS["cpu"], VARIANTS[name][0])
        assert replace(variant, name=config) == replace(CONFIGS[config], epochs=epochs)
    for name in ("DiFF-T causal", "DiFF-T centred", "DiFF-T centred 16 frames", "DiFF-T causal 24 epochs"):
        assert benchmark_plan.variant_config(CONFIGS["cpu"], VARIANTS[name][0]).model.track_head == 0
