"""What the benchmark synthesises, trains, scores and sweeps: its data, its variants
(trained and evaluation-only), its schedule and its side measurements. Torch-free: the
compute and the render modules both read it."""

from __future__ import annotations

import shlex
from dataclasses import dataclass, replace
from pathlib import Path

from diff_model.config import CAUSAL_WINDOW, CENTRED_WINDOW, LONG_CENTRED_WINDOW, learned_track, temporal_fields
from mmflow_data.annotate import AnnotateConfig
from mmflow_data.synth import SynthConfig
from mmflow_data.synth.write import TEST_SCENE, VAL_SCENE

#: The default data: 4096 training pairs, as 128 subjects x 33 frames, since the temporal
#: models' windows (up to 16 frames) need sequences several windows long, and the study's
#: scaling runs found DiFF's gain over its prior to grow with the pairs, whether from
#: subjects or frames; 464 test pairs of 16 unseen subjects, and as many validation subjects.
BENCH_TRAIN_SUBJECTS, BENCH_TRAIN_FRAMES = 128, 33
BENCH_TEST_SUBJECTS, BENCH_TEST_FRAMES = 16, 30
#: Epochs of every trained variant: the whole cosine schedule.
BENCH_EPOCHS = 12
#: Name prefix of the full model's extra-seed runs (reported for the spread, not in Table II).
SEED_RUN = "DiFF seed "
#: Validation pairs scored after every epoch (evenly spaced over the validation subjects).
LOG_VAL_SAMPLES = 160


#: name -> (config overrides, test-time prior). DiFF variants share the base config.
VARIANTS = {
    "DiFF": ({}, "doppler"),
    # the paper's ablation: the network sees no Doppler at all (Gaussian start, xyz-only input)
    "DiFF w/o Doppler prior": (
        {"prior": "gaussian", "eval_prior": "gaussian", "model": {"use_features": False}},
        "gaussian",
    ),
    "DiFF with MLP": ({"model": {"activation": "mlp"}}, "doppler"),
    "DiFF static conditioning": ({"model": {"conditioning": "static"}}, "doppler"),
    "flot": ({"method": "flot"}, None),
    # temporal DiFF (diff_model.model.temporal) with the hand-built track over the causal and the centred window
    "DiFF-T causal": (temporal_fields(CAUSAL_WINDOW), "doppler"),
    "DiFF-T centred": (temporal_fields(CENTRED_WINDOW), "doppler"),
    "DiFF-T centred 16 frames": (temporal_fields(LONG_CENTRED_WINDOW), "doppler"),
    # the causal model on a cosine schedule twice the benchmark's: its validation curve was
    # still falling at the 12-epoch run's last epoch (the learning-curve section); a count,
    # not a factor, so that its name holds under --full too
    "DiFF-T causal 24 epochs": ({**temporal_fields(CAUSAL_WINDOW), "epochs": 2 * BENCH_EPOCHS}, "doppler"),
    # the 16-frame centred model with the learned track, as the named '-16' configs have it
    "DiFF-T centred 16 frames learned track": (learned_track(temporal_fields(LONG_CENTRED_WINDOW)), "doppler"),
    # the online model with the learned track, on the causal schedule above: the named causal config trained 24 epochs
    "DiFF-T causal 24 epochs learned track": (
        learned_track({**temporal_fields(CAUSAL_WINDOW), "epochs": 2 * BENCH_EPOCHS}),
        "doppler",
    ),
}


#: The early stop of the 16-frame centred models' eval-only rows: the end time the '-16' configs took while they
#: trained from the two-frame 1 cm start noise, the best of their validation end-time table then; kept as a row so
#: that the report shows what stopping early gives now.
EARLY_STOP_END_TIME = 0.25


#: Eval-only variants: name (no commas: --variants splits on them) -> (the trained variant
#: whose weights they use, evaluation-only overrides, ``pipelines.study.factors.EVAL_ONLY_FIELDS``);
#: they train nothing.
EVAL_VARIANTS = {
    f"DiFF-T centred 16 frames t_end {EARLY_STOP_END_TIME:g}": (
        "DiFF-T centred 16 frames",
        {"ode_end_time": EARLY_STOP_END_TIME},
    ),
    f"DiFF-T centred 16 frames learned track t_end {EARLY_STOP_END_TIME:g}": (
        "DiFF-T centred 16 frames learned track",
        {"ode_end_time": EARLY_STOP_END_TIME},
    ),
}


def variant_source(name: str) -> tuple[str, dict]:
    """The variant whose run a variant trains or reuses, and its evaluation-only overrides
    (an eval-only variant: its source and ``EVAL_VARIANTS``' overrides; any other: itself, none)."""
    return EVAL_VARIANTS.get(name, (name, {}))


def variant_overrides(name: str) -> tuple[dict, str | None]:
    """A variant's training overrides and test-time prior (an eval-only one: its source's)."""
    return VARIANTS[variant_source(name)[0]]


def schedule_tag(name: str) -> str:
    """What follows the window in a temporal variant's row names, so that its rows are
    named apart from the same window's model of the plan: ', N epochs' for a variant
    trained on a schedule of its own (its overrides, or an eval-only variant's source's,
    set ``epochs``), ', learned track' for one with a learned track (``model.track_head``);
    '' for any other."""
    overrides = variant_overrides(name)[0]
    epochs = overrides.get("epochs")
    learned = overrides.get("model", {}).get("track_head")
    return (f", {epochs} epochs" if epochs else "") + (", learned track" if learned else "")


#: Epochs in a row that must lower a run's validation EPE3D beyond its interval for it to
#: go on (``TrainConfig.stop_when_flat``); 0: every run trains its whole cosine schedule,
#: since an early stop cuts it while the learning rate is still high (on this data the
#: validation EPE3D moves by up to 0.46 mm from one epoch to the next: the learning curves
#: of pipelines/results/report.md).
BENCH_STOP_WHEN_FLAT = 0


#: Epochs averaged on each side of that comparison when it is on (``TrainConfig.flat_window``):
#: one epoch against one reads the noise above as a flat curve.
BENCH_FLAT_WINDOW = 2


def variant_config(base, overrides: dict):
    model = replace(base.model, **overrides.get("model", {}))
    return replace(base, **{k: v for k, v in overrides.items() if k != "model"}, model=model)


@dataclass(frozen=True)
class BenchmarkPlan:
    """What the benchmark synthesises, trains and sweeps: ``train_subjects`` x ``frames``
    train pairs, ``test_subjects`` unseen subjects of ``test_frames`` frames (and as many
    validation subjects), the ``variants`` trained (DiFF always, ``diff_seeds`` seeds of
    it) for up to ``epochs`` (None: the config's) from the named base ``config``, each
    stopping once ``stop_when_flat`` epochs in a row did not lower its validation EPE3D
    (the mean of ``flat_window`` epochs) beyond the validation subjects' interval (0:
    every epoch), the ODE-steps sweep over ``sweep_steps`` on ``sweep_samples`` test
    pairs, and the milliFlow-format section when ``with_milliflow``. ``seed`` seeds the
    data and every training; ``jobs`` trainings run at once (worker processes sharing the
    cores; 1: one after another in this process)."""

    train_subjects: int = BENCH_TRAIN_SUBJECTS
    test_subjects: int = BENCH_TEST_SUBJECTS
    frames: int = BENCH_TRAIN_FRAMES
    test_frames: int | None = BENCH_TEST_FRAMES
    variants: tuple[str, ...] = (*VARIANTS, *EVAL_VARIANTS)
    diff_seeds: int = 2
    epochs: int | None = BENCH_EPOCHS
    stop_when_flat: int = BENCH_STOP_WHEN_FLAT
    flat_window: int = BENCH_FLAT_WINDOW
    config: str = "cpu"
    sweep_samples: int = 200
    sweep_steps: tuple[int, ...] = (1, 2, 5, 10, 20)
    seed: int = 2026
    with_milliflow: bool = True
    flow_rule: str = AnnotateConfig.flow
    label_rule: str = AnnotateConfig.labels
    jobs: int = 1

    def annotate_config(self) -> AnnotateConfig:
        """The ground truth's rules the shards are prepared with (``mmflow prepare --flow --labels``)."""
        return replace(AnnotateConfig(), flow=self.flow_rule, labels=self.label_rule)

    def synth_config(self) -> SynthConfig:
        return SynthConfig(
            train_sequences=self.train_subjects,
            test_scenes=(TEST_SCENE, VAL_SCENE),
            test_sequences=self.test_subjects,
            frames=self.frames,
            test_frames=self.test_frames,
            seed=self.seed,
        )

    def command(self, epochs: int, trained: list[str]) -> str:
        """The command line that makes this benchmark (``trained``: the variants' names)."""
        return (
            f"python -m pipelines.benchmark --train-subjects {self.train_subjects} --test-subjects "
            f"{self.test_subjects} --frames {self.frames} --test-frames {self.test_frames or self.frames} "
            f"--epochs {epochs} --stop-when-flat {self.stop_when_flat} --flat-window {self.flat_window} "
            f"--config {self.config} "
            f"--diff-seeds {self.diff_seeds} --variants "
            f"{shlex.quote(','.join(trained))} --seed {self.seed}"
            + ("" if self.with_milliflow else " --no-milliflow")
            + (f" --jobs {self.jobs}" if self.jobs > 1 else "")
            + (
                ""
                if self.annotate_config() == AnnotateConfig()
                else f" --flow {self.flow_rule} --labels {self.label_rule}"
            )
        )


PLAN = BenchmarkPlan()


def variant_run(out: Path, name: str) -> Path:
    """The run folder of a training-plan entry."""
    return out / "runs" / name.replace(" ", "_").replace("/", "")


def variant_plan(variants) -> dict:
    """name -> (config overrides, test-time prior) of each of ``variants`` (an eval-only one:
    its source's, ``variant_overrides``), in the order of VARIANTS, then EVAL_VARIANTS."""
    return {name: variant_overrides(name) for name in (*VARIANTS, *EVAL_VARIANTS) if name in variants}


def training_plan(variants, diff_seeds: int, seed: int) -> dict:
    """name -> (config overrides, test-time prior): DiFF, the full model's extra seeds
    ('DiFF seed S'), then the chosen variants (``variant_plan``)."""
    plan = {"DiFF": VARIANTS["DiFF"]}
    plan.update({f"{SEED_RUN}{seed + j}": ({"seed": seed + j}, "doppler") for j in range(1, diff_seeds)})
    plan.update({name: v for name, v in variant_plan(variants).items() if name != "DiFF"})
    return plan


#: End times scored (0 is the track start alone, without the flow network).
END_TIMES = (0.0, 0.25, 0.5, 0.75, 1.0)


#: Window lengths (frames, K included) scored per protocol.
CAUSAL_LENGTHS = (4, 6, 8, 10, 12)
CENTRED_LENGTHS = (6, 8, 10, 12, 16)


def window_offsets(protocol: str, frames: int) -> tuple[int, ...]:
    """The offsets besides K of a causal window (frames up to K + 1) or a centred one
    (about as many frames after K + 1 as before K) of ``frames`` frames."""
    if protocol == "causal":
        return tuple(range(-(frames - 2), 0)) + (1,)
    future = frames // 2
    past = frames - 1 - future
    return tuple(range(-past, 0)) + tuple(range(1, future + 1))


#: The rigid part track's rotation ridges scored on the validation subjects (m^2 per unit
#: of a part's mass, ``diff_model.model.rigid.TwistPrior``): from a lever of 1 cm to 30 cm,
#: the span from leaving omega to the Doppler to pinning it to zero.
RIGID_RIDGES_M2 = (1e-4, 1e-3, 1e-2, 1e-1)
#: The rigid part track's ridge in the main benchmark's oracle rows: the best of RIGID_RIDGES_M2
#: on the benchmark's validation subjects, both protocols (pipelines/results/tracks/report.md).
RIGID_TRACK_RIDGE_M2 = 0.1
#: The windows that sweep runs over: the temporal configs' causal and longest centred one.
RIGID_WINDOWS = {"causal": CAUSAL_WINDOW, "centred": LONG_CENTRED_WINDOW}


#: Starts per pair compared; the calibration is scored at the largest.
SPREAD_SAMPLES = (1, 4, 16)
#: Pairs scored per split (evenly spaced): each start costs a full ODE run.
SPREAD_PAIRS = 120
