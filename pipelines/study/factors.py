"""The model study's factors: each setting it trains, as overrides of a base config, and
the default they are compared against. ``run`` runs them and ``render`` renders
them; both read them from here."""

from __future__ import annotations

from diff_model.config import CONFIGS, HAND_BUILT_TRACK

#: factor -> settings: (label, config overrides, dataset name). The first factor's first
#: setting is the default every other one is compared against.
FACTORS: dict[str, list[tuple[str, dict, str]]] = {
    "default": [("cpu config", {}, "base")],
    # the committed runs' default trained from radial_gt_noisy and saw centred xyz + r_hat; the default has
    # since gone back to centred xyz, so 'centred xyz (the paper)' now repeats the default in a new study
    "training prior": [
        ("radial_gt (the paper)", {"prior": "radial_gt"}, "base"),
        ("doppler (the authors' code)", {"prior": "doppler"}, "base"),
    ],
    "input geometry": [
        ("centred xyz (the paper)", {"model": {"input_geometry": "centred"}}, "base"),
        ("absolute xyz", {"model": {"input_geometry": "absolute"}}, "base"),
    ],
    "warping": [("backward (PC-Warp)", {"model": {"warp": "backward"}}, "base")],
    # growing pairs at 15 frames each (the default is 48 x 15) ...
    "data: subjects": [(f"{n} subjects x 15 frames", {}, f"s{n}_f15") for n in (16, 128)],
    # ... and equal pairs from fewer or more subjects: 16 x 45 against the default, 448 x 5 against 128 x 15
    "data: frames": [("16 subjects x 45 frames", {}, "s16_f45"), ("448 subjects x 5 frames", {}, "s448_f5")],
    "radar": [("ideal radar (exact hits)", {}, "ideal")],
    # does the largest dataset gain from longer training (its curve still falls at the budget)?
    "training length": [("128 subjects x 15 frames, 3x the samples", {"budget_x": 3}, "s128_f15")],
    "decoder widths": [("512 -> 256", {"model": {"decoder_widths": [512, 256]}}, "base")],
    "features": [("xyz only (no velocity, power)", {"model": {"use_features": False}}, "base")],
    "sigma": [(f"sigma {s:g}", {"sigma": s}, "base") for s in (0.1, 0.001)],
    "FLOT": [("FLOT, same protocol", {"method": "flot"}, "base")],
}

#: The paper's two-frame DiFF as overrides of a temporal config (the temporal fields back at their defaults).
TWO_FRAME_OVERRIDES = {
    "method": "diff",
    "seg_weight": 0.0,
    "track_weight": 0.0,
    "model": {
        "window_offsets": [1],
        "parts": 0,
        "seg_hidden": 0,
        "track_gain": 0.0,
        "multi_frame_cost": False,
        "track_condition": False,
        "track_head": 0,
    },
}

#: The temporal study (a temporal base config, e.g. ``--config cpu-t-centred``): each
#: component of temporal DiFF changed against the temporal default, and the two-frame
#: model on the same data. The default's label is filled in by ``factors_for``.
TEMPORAL_FACTORS: dict[str, list[tuple[str, dict, str]]] = {
    "default": [("", {}, "base")],
    "track start": [
        ("no track start (lambda 0)", {"track_weight": 0.0, "model": {"track_gain": 0.0, "track_head": 0}}, "base")
    ],
    "segmentation loss": [
        ("no segmentation loss (weight 0)", {"seg_weight": 0.0}, "base"),
        ("weight 1e-4 (10x the default)", {"seg_weight": 1e-4}, "base"),
        ("weight 1e-3 (100x the default)", {"seg_weight": 1e-3}, "base"),
    ],
    # the base has a 64-channel hidden layer in its head (config.TEMPORAL_SEG_HIDDEN)
    "segmentation head": [
        ("one linear layer (no hidden layer)", {"model": {"seg_hidden": 0}}, "base"),
        # evidence one frame lacks: the other frames' features at each point's nearest returns
        ("window evidence (the other frames' nearest returns)", {"model": {"seg_window": True}}, "base"),
    ],
    # is more synthetic data still the lever for DiFF-T? (the default: --train-subjects 48 --frames 33)
    "data: subjects": [(f"{n} subjects x 33 frames", {}, f"s{n}_f33") for n in (128, 256)],
    # each frame of a run of consecutive pairs encoded once: 1.18x the two-frame step against 2.95x for random
    # pairs (speed.md, paper-t-centred); adopted if it costs no more than the seed spread
    "run batches": [("run batches (runs of consecutive pairs)", {"run_batches": True}, "base")],
    # evaluation only: the default's own weights, sampled with fewer Euler steps (the default takes 10)
    "ODE steps": [(f"{n} ODE step{'s' * (n > 1)} (the default's weights)", {"steps": n}, "base") for n in (1, 2, 4)],
    "two frames": [("the paper's two-frame DiFF, same data", TWO_FRAME_OVERRIDES, "base")],
    "multi-frame cost volume": [("multi-frame cost volume on", {"model": {"multi_frame_cost": True}}, "base")],
    # the network told the noise-free track start apart from the noisy state it integrates (the centred
    # network adds nothing to its track start on the benchmark); +0.16 mm, one seed: off
    "track condition": [("track start in the condition", {"model": {"track_condition": True}}, "base")],
    # the start state's noise (the paper's 0.01 m): 0.02, 0.003 and 0.001 m cost 0.23, 0.50 and 0.91 mm (one
    # seed each, pipelines/results/archive/temporal_study_start): DiFF-T keeps 0.01, whatever its better start
    "start noise": [
        (f"start noise sigma {s:g} m (the default 0.01)", {"sigma": s}, "base") for s in (0.02, 0.003, 0.001)
    ],
    # the start trained from is the noisy radial truth; at test time it is the measured Doppler, whose errors
    # differ: trained from the measured Doppler, the network sees at test time the start it learned from
    "training prior": [("doppler (the test-time prior)", {"prior": "doppler"}, "base")],
    # the named temporal configs' track is learned (config.TEMPORAL_TRACK_HIDDEN): against the centroid fit alone
    "hand-built track": [("hand-built track (nothing learned)", HAND_BUILT_TRACK, "base")],
}


#: Config fields that change evaluation only: a setting that overrides nothing else trains no
#: model of its own; it scores the default run of its seed again (``study.reevaluated_run``).
EVAL_ONLY_FIELDS = frozenset({"steps", "ode_end_time"})


def is_temporal(config: str) -> bool:
    """Whether a named base config is temporal DiFF (method diff-t)."""
    return config in CONFIGS and CONFIGS[config].method == "diff-t"


def factors_for(config: str) -> dict[str, list[tuple[str, dict, str]]]:
    """The factors of a study over ``config``: ``FACTORS`` for a two-frame base config
    (default label 'cpu config'), ``TEMPORAL_FACTORS`` for a temporal one (default label
    '<config> config')."""
    if not is_temporal(config):
        return FACTORS
    return {**TEMPORAL_FACTORS, "default": [(default_label(config), {}, "base")]}


def default_label(config: str) -> str:
    """The default's setting label in a study over ``config`` ('cpu config' for the two-frame
    studies, whatever their base config, so that their study.json files stay resumable)."""
    return f"{config} config" if is_temporal(config) else "cpu config"
