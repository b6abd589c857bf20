"""The speed benchmark's temporal DiFF rows: its training step and inference against the
two-frame model, and the causal model online, frame by frame."""

from __future__ import annotations

import torch

from diff_model.config import CONFIGS, HAND_BUILT_TRACK
from diff_model.predict.methods import build_model, predictor_for
from pipelines.bench_speed.harness import interleaved_times, ratio_fields
from pipelines.bench_speed.training import synthetic_window_samples, temporal_training_step
from pipelines.benchmark.plan import variant_config


def bench_temporal(repeats: int, n_points: int = 512, batch: int = 16, base: str = "paper") -> list[dict]:
    """The temporal models' training step and their inference per pair (a sequence's
    pairs in order, each context frame encoded once), each against the two-frame model,
    interleaved repeat by repeat."""

    rows = []
    names = [base, f"{base}-t-causal", f"{base}-t-centred"]
    closures = [temporal_training_step(c, n_points, batch) for c in names]
    closures += [temporal_training_step(c, n_points, batch, runs=True) for c in names[1:]]
    times = interleaved_times(closures, repeats, warmup=1)
    labels = [f"{name}, random pairs" for name in names[1:]] + [f"{name}, run batches" for name in names[1:]]
    for label, t in zip(labels, times[1:]):
        timed = ratio_fields(t, times[0])
        rows.append(
            {
                "what": f"training step, {label}, N={n_points}, batch {batch}",
                **timed,
                "samples_per_s": batch / timed["median_ms"] * 1000,
                "against": f"{base} two-frame step",
                "target": "<= 1.5",
            }
        )
    for name in names[1:]:
        models = [(build_model(CONFIGS[c]).eval(), CONFIGS[c]) for c in (base, name)]
        samples = synthetic_window_samples(24, n_points, CONFIGS[name].model.window_offsets)

        def sequence(model, cfg):  # a new predictor each pass: no frame stays encoded from the last one
            predictor = predictor_for(model, cfg, "doppler")
            return [predictor.predict(s) for s in samples]

        t_two, t_t = interleaved_times(
            [lambda m=m, c=c: sequence(m, c) for m, c in models], max(2, repeats // 2), warmup=1
        )
        timed = ratio_fields(t_t, t_two)
        rows.append(
            {
                "what": f"inference per pair, {name}, N={n_points}, {len(samples)} consecutive pairs",
                **timed,
                "median_ms": timed["median_ms"] / len(samples),
                "against_ms": timed["against_ms"] / len(samples),
                "against": f"{base} two-frame model",
                "target": "<= 1.5",
            }
        )
    return rows


#: What the online row of the causal config with the hand-built track adds to the config's name.
HAND_BUILT_TRACK_WORDS = " with the hand-built track"


#: The online target of causal DiFF-T: the Arbe radar's frame rate, one prediction per
#: frame as the frames arrive (frames/s).
ONLINE_TARGET_FPS = 30


def bench_online(repeats: int, n_points: int = 512, base: str = "paper", frames: int = 24) -> list[dict]:
    """Causal DiFF-T predicting one sequence frame by frame, as it would online (each frame
    encoded once, its window's other frames from the predictor's memory), at its config's
    ODE steps, at 1 step and with the hand-built track, interleaved with the two-frame model
    at its own steps; frames/s against the radar's ``ONLINE_TARGET_FPS``."""
    causal = f"{base}-t-causal"
    hand_built = f"{causal}{HAND_BUILT_TRACK_WORDS}"
    configs = {
        base: CONFIGS[base],
        causal: CONFIGS[causal],
        hand_built: variant_config(CONFIGS[causal], HAND_BUILT_TRACK),
    }
    samples = synthetic_window_samples(frames, n_points, CONFIGS[causal].model.window_offsets)
    torch.manual_seed(0)
    models = {name: build_model(cfg).eval() for name, cfg in configs.items()}

    def sequence(config: str, steps: int | None):  # a new predictor each pass: nothing stays encoded
        predictor = predictor_for(models[config], configs[config], "doppler", steps)
        return [predictor.predict(s) for s in samples]

    runs = [(base, None), (causal, None), (causal, 1), (hand_built, None)]
    times = interleaved_times([lambda c=c, k=k: sequence(c, k) for c, k in runs], max(2, repeats // 2), warmup=1)
    rows = []
    for (config, steps), t in zip(runs[1:], times[1:]):
        timed = ratio_fields(t, times[0])
        per_frame_ms = timed["median_ms"] / len(samples)
        rows.append(
            {
                "what": f"online prediction, {config}, {steps or configs[config].steps} ODE steps, N={n_points}, "
                f"{len(samples)} frames of one sequence in order",
                **timed,
                "median_ms": per_frame_ms,
                "against_ms": timed["against_ms"] / len(samples),
                "frames_per_s": 1000 / per_frame_ms,
                "against": f"{base} two-frame model, {CONFIGS[base].steps} steps",
                "target": f">= {ONLINE_TARGET_FPS} frames/s",
            }
        )
    return rows
