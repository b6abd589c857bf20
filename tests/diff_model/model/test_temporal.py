"""Temporal DiFF: the shards' windows, the part track's arithmetic, the temporal model as
a superset of the paper's DiFF, and its configs' refusals."""

import dataclasses
import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import (
    CONFIGS,
    HAND_BUILT_TRACK,
    TEMPORAL_SEG_HIDDEN,
    TEMPORAL_TRACK_HIDDEN,
    TEMPORAL_TRACK_WEIGHT,
    ConfigError,
    RunOptions,
    from_dict,
    protocol,
)
from diff_model.data.batch import collate_pairs
from diff_model.data.pairs import FixedSizePairs, RunBatches, open_split, pair_runs, random_radar_symmetry
from diff_model.evaluation.evaluate import evaluate
from diff_model.evaluation.metrics import label_error_split, segmentation_accuracy, top_confusions
from diff_model.model.network import DiFF
from diff_model.model.temporal import TemporalDiFF, part_start_noise, window_evidence
from diff_model.model.track import part_velocities, ragged_part_velocities, track_start, weighted_slope
from diff_model.predict.baselines import PartTrack
from diff_model.predict.methods import training_loss
from diff_model.predict.predictors import DiFFPredictor, TemporalPredictor
from diff_model.training.checkpoint import model_from_checkpoint
from diff_model.training.loop import train
from mmflow_data.errors import UserError
from mmflow_data.shards import ShardAttrs, ShardFile, write_sequence_shard
from mmflow_data.skeleton import PART_NAMES, mirror_permutation
from tests.conftest import assert_same_training_step, count_encoder_rows, eval_args, predict_args


def _frames(ks, n=6, seed=0, empty=()):
    rng = np.random.default_rng(seed)
    return {
        k: {
            "points": rng.normal(size=(0 if k in empty else n, 3)),
            "power": rng.normal(size=0 if k in empty else n),
            "velocity": rng.normal(size=0 if k in empty else n),
            "part": rng.integers(0, 3, 0 if k in empty else n).astype(np.uint8),
            "empty": k in empty,
        }
        for k in ks
    }


def test_windows_stop_at_gaps_and_ends_and_skip_empty_frames(tmp_path):
    """Frames 0..3, 5..7 (4 missing), 6 empty: from K = 2 the window reaches back to 0 and
    forward to 3, never across the gap to 5; from K = 5, frame 6 is empty and 7 lies
    beyond it in K but not across a gap, so 7 is kept."""
    path = tmp_path / "s.h5"
    write_sequence_shard(path, _frames([0, 1, 2, 3, 5, 6, 7], empty=(6,)), ShardAttrs(split="train", sequence="s"))
    sf = ShardFile(path)
    offsets = (-3, -2, -1, 1, 2, 3)
    assert sorted(sf.window(2, offsets)) == [-2, -1, 1]
    assert sorted(sf.window(5, offsets)) == [2]
    got = sf.window(2, offsets)[-2]
    assert np.allclose(got["points"], sf.frame(0)["points"]) and got["feat"].shape == (6, 2)
    assert np.array_equal(got["part"], sf.frame(0)["part"])
    sf.close()


def test_weighted_slope_equals_numpy_polyfit():
    rng = np.random.default_rng(1)
    offsets = np.array([-3.0, -1.0, 0.0, 1.0, 4.0])
    values = rng.normal(size=(2, 5, 3, 3))
    weights = rng.uniform(0.5, 3.0, size=(2, 5, 3))
    weights[1, :, 2] = [0, 0, 2.0, 0, 0]  # one frame only: undetermined, zero
    got = weighted_slope(torch.tensor(offsets), torch.tensor(values), torch.tensor(weights)).numpy()
    for b in range(2):
        for p in range(3):
            if b == 1 and p == 2:
                assert np.all(got[b, p] == 0)
                continue
            for c in range(3):  # polyfit's weights multiply the residuals: sqrt of ours
                slope = np.polyfit(offsets, values[b, :, p, c], 1, w=np.sqrt(weights[b, :, p]))[0]
                assert got[b, p, c] == pytest.approx(slope, rel=1e-9, abs=1e-12)


def test_track_recovers_rigid_part_translations_and_drops_invalid_frames():
    """Every part moving at its own constant velocity: with its labels the track's slope
    is that velocity, and the start is the radial prior plus its tangential share, which
    with the true radial share is the velocity itself. An invalid frame (moved far away)
    is ignored."""
    rng = np.random.default_rng(2)
    offsets = torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0])
    labels = rng.integers(0, 3, 40)
    v = rng.normal(scale=0.01, size=(3, 3))
    base = rng.normal(size=(40, 3)) + [0, 3.5, 0]
    xyz = np.stack([base + o * v[labels] for o in offsets.numpy()])
    xyz[4] += 10.0
    weights = np.eye(3)[labels][None].repeat(5, 0)
    valid = torch.tensor([[True, True, True, True, False]])
    got = part_velocities(offsets, torch.tensor(xyz)[None], torch.tensor(weights)[None], valid)
    assert np.allclose(got[0].numpy(), v, atol=1e-12)
    ragged = ragged_part_velocities(
        offsets, [torch.tensor(x)[None] for x in xyz], [torch.tensor(w)[None] for w in weights], valid
    )
    assert torch.allclose(ragged, got)
    r = base / np.linalg.norm(base, axis=1, keepdims=True)
    radial = (v[labels] * r).sum(1, keepdims=True) * r
    s0 = track_start(torch.tensor(radial)[None], torch.tensor(base)[None], torch.tensor(weights[2])[None], got, 1.0)
    assert np.allclose(s0[0].numpy(), v[labels], atol=1e-12)


def test_track_start_follows_the_radar_symmetry():
    """Turning the scene about the radar's vertical axis (and mirroring it) turns the
    track start with it: the augmentation keeps the track's meaning."""
    g = torch.Generator().manual_seed(0)
    xyz = torch.randn(1, 5, 30, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 3.5, 0.0])
    w = torch.softmax(torch.randn(1, 5, 30, 4, generator=g, dtype=torch.float64), -1)
    radial = torch.randn(1, 30, 3, generator=g, dtype=torch.float64) * 0.01
    offsets = torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0])
    valid = torch.ones(1, 5, dtype=torch.bool)
    for seed in range(4):
        R = torch.tensor(random_radar_symmetry(np.random.default_rng(seed)))

        def start(x, rad):
            return track_start(rad, x[:, 2], w[:, 2], part_velocities(offsets, x, w, valid), 1.0)

        assert torch.allclose(start(xyz @ R.T, radial @ R.T), start(xyz, radial) @ R.T, atol=1e-12)


def test_training_windows_turn_with_the_pair_and_offsets_one_change_nothing(shard_dir, monkeypatch):
    split = open_split(shard_dir, "train")
    plain = FixedSizePairs(split, 32, seed=4, augment=True)[3]
    same = FixedSizePairs(open_split(shard_dir, "train"), 32, seed=4, augment=True, window_offsets=(1,))[3]
    assert set(plain) == set(same) and all(torch.equal(plain[k], same[k]) for k in plain)
    win = FixedSizePairs(
        open_split(shard_dir, "train"), 32, seed=4, augment=True, window_offsets=(-2, -1, 1, 2), labels=True
    )[3]
    assert all(torch.equal(plain[k], win[k]) for k in plain)  # the pair's own points do not depend on the window
    assert win["win_pc"].shape == (3, 32, 3) and win["win_valid"].dtype == torch.bool
    assert win["part1"].shape == (32,) and win["win_part"].shape == (3, 32)
    # one turn for every frame of the window
    R = random_radar_symmetry(np.random.default_rng(9))
    items = {}
    for name, turn in (("turned", R), ("still", np.eye(3))):
        monkeypatch.setattr("diff_model.data.pairs.random_radar_symmetry", lambda rng, turn=turn: turn)
        items[name] = FixedSizePairs(
            open_split(shard_dir, "train"), 32, seed=4, augment=True, window_offsets=(-2, -1, 1, 2)
        )[3]
    Rt = torch.tensor(R.T, dtype=torch.float32)
    for key in ("pc1", "pc2", "win_pc", "flow"):
        assert torch.allclose(items["turned"][key], items["still"][key] @ Rt, atol=1e-6)
    # a mirror swaps the body's sides, and with them the left and right part labels
    names = list(open_split(shard_dir, "train").attrs().part_names)
    perm = mirror_permutation(names)
    assert names[perm[names.index("left_hand")]] == "right_hand" and perm[names.index("head")] == names.index("head")
    mirror = np.diag([-1.0, 1.0, 1.0])
    labelled = {}
    for name, turn in (("mirrored", mirror), ("still", np.eye(3))):
        monkeypatch.setattr("diff_model.data.pairs.random_radar_symmetry", lambda rng, turn=turn: turn)
        labelled[name] = FixedSizePairs(
            open_split(shard_dir, "train"), 32, seed=4, augment=True, window_offsets=(-2, -1, 1, 2), labels=True
        )[3]
    for key in ("part1", "part2"):
        assert torch.equal(labelled["mirrored"][key], torch.as_tensor(perm)[labelled["still"][key]])
    still, mirrored = labelled["still"]["win_part"], labelled["mirrored"]["win_part"]
    assert torch.equal(mirrored[still >= 0], torch.as_tensor(perm)[still[still >= 0]])


@pytest.mark.slow
def test_default_temporal_model_is_the_paper_diff(shard_dir):
    """method diff-t with the defaults (window (1,), no head, no track): the same
    parameters, loss and predictions as the two-frame DiFF."""
    cfg = CONFIGS["tiny"]
    t_cfg = replace(cfg, method="diff-t")
    torch.manual_seed(0)
    two = DiFF(cfg.model)
    temporal = TemporalDiFF(t_cfg.model)
    assert two.state_dict().keys() == temporal.state_dict().keys()
    temporal.load_state_dict(two.state_dict())
    pairs = FixedSizePairs(open_split(shard_dir, "train"), 32, seed=1)
    batch = next(iter(torch.utils.data.DataLoader(pairs, 4, collate_fn=collate_pairs)))
    a = training_loss(two, batch, cfg, torch.Generator().manual_seed(5))
    b = training_loss(temporal, batch, t_cfg, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    res = evaluate(
        {"two": DiFFPredictor(two, cfg), "t": TemporalPredictor(temporal, t_cfg)},
        shard_dir,
        "test",
        progress=False,
        max_samples=3,
        warmup=0,
    )
    for x, y in zip(res["two"]["per_sample"], res["t"]["per_sample"]):
        assert x["epe3d_mm"] == y["epe3d_mm"]


@pytest.mark.slow
def test_temporal_model_predicts_every_pair_of_a_short_sequence(shard_dir, tmp_path):
    """A centred window longer than the 8-frame test sequence: every pair still gets a
    prediction (the missing frames masked), and the track baselines score the same pairs."""

    cfg = replace(CONFIGS["tiny-t-centred"], epochs=1)
    train(shard_dir, cfg, tmp_path / "run", RunOptions(progress=False))
    model, cfg = model_from_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert isinstance(model, TemporalDiFF) and protocol(cfg.model) == "centred"
    preds = {
        "t": TemporalPredictor(model, cfg),
        "track": TemporalPredictor(model, cfg, steps=0),
        "gt": PartTrack(cfg.model.window_offsets, cfg.model.parts),
    }
    res = evaluate(preds, shard_dir, "test", progress=False, warmup=0)
    n = len(open_split(shard_dir, "test"))
    for r in res.values():
        assert len(r["per_sample"]) == n and np.isfinite(r["aggregate"]["epe3d_mm"])
    assert "oracle" in preds["gt"].name and "future frames" in preds["t"].name
    # each context frame encoded once for all the pairs that see it: the same flows as
    # encoding every window afresh
    ds = open_split(shard_dir, "test", window_offsets=cfg.model.window_offsets)
    shared = TemporalPredictor(model, cfg)
    pair_passes, encode_pair = [], model.encode_pair
    for i in range(len(ds)):
        fresh = TemporalPredictor(model, cfg).predict(ds[i])
        model.encode_pair = lambda b: pair_passes.append(1) or encode_pair(b)
        assert np.array_equal(shared.predict(ds[i]), fresh)
        del model.encode_pair
    assert len(shared._encoded) > 0
    # frame K, met before in an earlier pair's window, is not encoded again for its own pair
    assert len(pair_passes) < len(ds)
    # under 'frame' centring, frame K + 1 is kept too: one new frame per pair along a sequence
    framed_cfg = replace(cfg, model=replace(cfg.model, centring="frame"))
    framed = TemporalDiFF(framed_cfg.model)
    framed.load_state_dict(model.state_dict())
    shared, encoded = TemporalPredictor(framed, framed_cfg), []
    for i in range(len(ds)):
        fresh = TemporalPredictor(framed, framed_cfg).predict(ds[i])
        framed.encoder.forward = lambda x, *a, f=type(framed.encoder).forward: (
            encoded.append(x.shape[0]) or f(framed.encoder, x, *a)
        )
        assert np.allclose(shared.predict(ds[i]), fresh, rtol=0, atol=1e-7)
        del framed.encoder.forward
    frames = {(s["sequence"], s["k"] + o) for s in ds.samples for o in (0, 1)}
    assert sum(encoded) == len(frames)  # each frame of the split encoded once


@pytest.mark.parametrize(
    "offsets, words",
    [
        ([-1, 2], "must hold 1"),
        ([1, 1, -1], "twice"),
        ([0, 1], "not hold 0"),
        ([1, 99], "beyond"),
        ([1, "2"], "integers"),
    ],
)
def test_bad_window_offsets_are_refused_naming_the_field(offsets, words):
    with pytest.raises(ConfigError, match=rf"model.window_offsets.*{words}"):
        from_dict({"name": "tiny-t-causal", "model": {"window_offsets": offsets}})


def test_temporal_fields_on_a_two_frame_method_are_refused():
    with pytest.raises(ConfigError, match="model.window_offsets.*only method 'diff-t'"):
        from_dict({"name": "tiny", "model": {"window_offsets": [-1, 1]}})
    with pytest.raises(ConfigError, match="track_gain.*segmentation head"):
        from_dict({"name": "tiny-t-causal", "model": {"parts": 0, "seg_hidden": 0}, "seg_weight": 0.0})
    with pytest.raises(ConfigError, match="model.seg_hidden = 8: only method 'diff-t'"):
        from_dict({"name": "tiny", "model": {"seg_hidden": 8}})
    with pytest.raises(ConfigError, match="model.seg_hidden = 8: needs the segmentation head"):
        from_dict({"name": "tiny-t-causal", "model": {"parts": 0, "seg_hidden": 8, "track_gain": 0}, "seg_weight": 0})


def test_a_wider_segmentation_head_trains_through_its_hidden_layer(shard_dir):
    cfg = from_dict({"name": "tiny-t-causal", "model": {"seg_hidden": 8}})
    torch.manual_seed(0)
    model = TemporalDiFF(cfg.model)
    assert [type(m).__name__ for m in model.segment] == ["Linear", "SiLU", "Linear"]
    assert model.segment[0].out_features == 8 and model.segment[2].out_features == cfg.model.parts
    pairs = FixedSizePairs(
        open_split(shard_dir, "train"), 32, seed=1, window_offsets=cfg.model.window_offsets, labels=True
    )
    batch = collate_pairs([pairs[i] for i in range(2)])
    out = model(batch, cfg, torch.Generator().manual_seed(0))
    assert out.seg_logits.shape == (2, 64, cfg.model.parts)
    training_loss(model, batch, cfg, torch.Generator().manual_seed(0)).backward()
    assert model.segment[0].weight.grad.abs().sum() > 0
    one_layer = replace(CONFIGS["tiny-t-causal"].model, seg_hidden=0)
    assert isinstance(TemporalDiFF(one_layer).segment, torch.nn.Linear)
    assert CONFIGS["tiny-t-causal"].model.seg_hidden == TEMPORAL_SEG_HIDDEN  # the temporal configs' head


def test_window_evidence_averages_the_other_valid_frames_nearest_returns():
    xyz = [torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]]), torch.tensor([[[0.1, 0, 0], [1.1, 0, 0], [5.0, 0, 0]]])]
    xyz.append(torch.tensor([[[0.0, 0, 0]]]))
    feats = [torch.tensor([[[1.0], [2.0]]]), torch.tensor([[[10.0], [20.0], [30.0]]]), torch.tensor([[[99.0]]])]
    valid = torch.tensor([[True, True, False]])  # the third frame is masked: it adds nothing
    got = window_evidence(xyz, feats, valid, k=1)
    assert got[0].tolist() == [[[10.0], [20.0]]]  # frame 1's nearest return to each point of frame 0
    assert got[1].tolist() == [[[1.0], [2.0], [2.0]]]
    assert got[2].tolist() == [[[5.5]]]  # a masked frame still gets evidence from the valid ones
    k2 = window_evidence(xyz, feats, valid, k=2)[0]
    assert k2.tolist() == [[[15.0], [15.0]]]
    assert window_evidence(xyz[:1], feats[:1], valid[:, :1])[0].abs().sum() == 0  # no other frame: zero


def test_the_window_evidence_head_labels_from_the_window_and_trains(shard_dir):
    cfg = from_dict({"name": "tiny-t-causal", "epochs": 1, "model": {"seg_window": True}})
    torch.manual_seed(0)
    model = TemporalDiFF(cfg.model)
    assert model.segment[0].in_features == 2 * cfg.model.width
    pairs = FixedSizePairs(
        open_split(shard_dir, "train"), 32, seed=1, window_offsets=cfg.model.window_offsets, labels=True
    )
    batch = collate_pairs([pairs[i] for i in range(2)])
    training_loss(model, batch, cfg, torch.Generator().manual_seed(0)).backward()
    assert model.segment[0].weight.grad[:, cfg.model.width :].abs().sum() > 0  # the window half learns
    ds = open_split(shard_dir, "test", window_offsets=cfg.model.window_offsets)
    pred = TemporalPredictor(model.eval(), cfg)
    sample = ds[len(ds) // 2]
    labels = pred.segment(sample)
    assert labels.shape == (len(sample["pc1"]),) and np.isfinite(pred.predict(sample)).all()
    _, enc, ctx = pred._inputs(sample)
    with torch.no_grad():
        windowed = model.frame_logits(*model.window_frames(enc, ctx))[0][0]
        pair_only = model.frame_logits(*model.window_frames(enc, None))[0][0]
    assert np.array_equal(windowed.argmax(-1).numpy(), labels)
    assert not torch.allclose(windowed, pair_only)  # the context frames' evidence changes the logits
    with pytest.raises(ConfigError, match="model.seg_window = True: only method 'diff-t'"):
        from_dict({"name": "tiny", "model": {"seg_window": True}})


def test_segmentation_accuracy_counts_points_per_part():
    got = segmentation_accuracy(
        [np.array([0, 1, 1]), np.array([2, 2])], [np.array([0, 1, 2]), np.array([2, 0])], ["a", "b", "c"]
    )
    assert got["accuracy"] == pytest.approx(60.0) and got["points"] == 5
    assert got["per_part"]["a"] == {"recall": 50.0, "points": 2}
    assert got["per_part"]["c"]["recall"] == 50.0 and got["per_part"]["b"]["recall"] == 100.0
    assert got["confusion"] == [[1, 0, 1], [0, 1, 0], [0, 1, 1]] and got["names"] == ["a", "b", "c"]


def test_label_errors_split_into_neighbour_mirror_and_elsewhere():
    names = list(PART_NAMES)
    i = {n: names.index(n) for n in ("pelvis", "left_thigh", "right_thigh", "left_shin", "head", "left_hand")}
    truth = [i["left_thigh"]] * 4 + [i["left_shin"], i["head"]]
    # left_thigh -> pelvis (its parent), -> right_thigh (its mirror), -> left_shin (its child), right once;
    # left_shin -> head: elsewhere; head right
    pred = [i["pelvis"], i["right_thigh"], i["left_shin"], i["left_thigh"], i["head"], i["head"]]
    got = segmentation_accuracy([np.array(pred)], [np.array(truth)], names)
    assert got["error_split"] == {"wrong": 4, "neighbour": 50.0, "mirror": 25.0, "elsewhere": 25.0}
    top = top_confusions(got, count=10)
    assert ("left_shin", "head", 100.0) in top and len(top) == 4
    assert label_error_split(np.zeros((3, 3)), ["a", "b", "c"])["wrong"] == 0  # nothing wrong, parts unknown


@pytest.mark.slow
@pytest.mark.parametrize(
    "learned", ["", "{}", '{"track_rotation": true}'], ids=["hand-built track", "learned track", "learned rigid track"]
)
def test_the_command_line_trains_predicts_and_evaluates_a_causal_model(shard_dir, tmp_path, learned):
    """The protocol travels with the checkpoint: predict reads the window from the shard,
    eval names the protocol in its table; a two-frame checkpoint keeps its DiFF row. A
    model with the learned track, with each part's rotation or without, goes through the
    same commands."""

    run, config = tmp_path / "run", "tiny-t-causal"
    if learned:
        config = str(tmp_path / "learned.json")
        model = {"track_head": 8, **json.loads(learned)}
        (tmp_path / "learned.json").write_text(
            json.dumps({"name": "tiny-t-causal", "track_weight": 1.0, "model": model})
        )
    r = CliRunner().invoke(
        dm, ["train", "--shards", str(shard_dir), "--config", config, "--out", str(run), "--epochs", "1"]
    )
    assert r.exit_code == 0, r.output
    shard = next((shard_dir / "test").rglob("*.h5"))
    out = tmp_path / "p.npy"
    r = CliRunner().invoke(dm, predict_args(run / "checkpoint.pt", shard, 3, out))
    assert r.exit_code == 0, r.output
    assert np.isfinite(np.load(out)).all()
    r = CliRunner().invoke(dm, eval_args(shard_dir, run / "checkpoint.pt", tmp_path / "eval", "--baselines", "doppler"))
    assert r.exit_code == 0, r.output
    assert "DiFF-T, causal 8 frames" in (tmp_path / "eval" / "table.md").read_text()


def test_pair_runs_cut_at_gaps_files_and_length():

    samples = [{"file": f, "k": k} for f, ks in (("a.h5", [0, 1, 2, 3, 4, 6, 7]), ("b.h5", [0, 1])) for k in ks]
    runs = pair_runs(samples[::-1], 3)[::-1]  # the index order does not matter
    assert runs.tolist() == [0, 0, 0, 1, 1, 2, 2, 3, 3]
    batches = list(RunBatches(runs, seed=0, epoch=0))
    assert sorted(sorted(b) for b in batches) == [[0, 1, 2], [3, 4], [5, 6], [7, 8]]
    assert list(RunBatches(runs, 0, 1)) != batches or list(RunBatches(runs, 0, 2)) != batches  # reshuffled per epoch
    ranks = [list(RunBatches(runs, 0, 0, rank=r, world=3)) for r in range(3)]
    assert len({len(r) for r in ranks}) == 1 and len(ranks[0]) == len(RunBatches(runs, 0, 0, 0, 3)) == 1
    pairs = list(RunBatches(runs, 0, 0, per_batch=2))  # two whole runs a batch, in the same seeded order
    assert len(pairs) == len(RunBatches(runs, 0, 0, per_batch=2)) == 2
    assert pairs == [batches[0] + batches[1], batches[2] + batches[3]]
    assert len(list(RunBatches(runs, 0, 0, per_batch=3))) == len(RunBatches(runs, 0, 0, per_batch=3)) == 2


@pytest.mark.parametrize("centring", ["source", "frame"])
def test_a_run_batch_shares_each_frame_and_encodes_it_once_with_the_naive_result(shard_dir, monkeypatch, centring):
    """Pairs of one run see the same points of a shared frame and the same turn, so that
    the model may encode it once: the loss and its gradients equal those of encoding
    every pair's window on its own. Under 'frame' centring the pairs' own frames K + 1
    are shared too."""

    split = open_split(shard_dir, "train")
    window = (-2, -1, 1, 2)
    runs = pair_runs(split.samples, 4)
    data = FixedSizePairs(split, 32, seed=2, augment=True, window_offsets=window, labels=True, runs=runs)
    members = np.flatnonzero(runs == runs[0])
    batch = collate_pairs([data[int(i)] for i in members])
    keys = batch.win_key
    assert len(members) == 4 and (keys >= 0).sum() > 0
    flat_pc, flat_key = batch.win_pc.reshape(-1, 32, 3), keys.reshape(-1)
    shared_keys = 0
    for key in flat_key[flat_key >= 0].unique():
        same = flat_pc[flat_key == key]
        shared_keys += len(same) > 1
        assert all(torch.equal(same[0], x) for x in same)  # one frame, one draw, one turn
    assert shared_keys > 0
    reused = 0
    for b_i, own in enumerate(batch.pair_key):  # a pair's frame K in another pair's window: the same points
        for x in flat_pc[flat_key == own]:
            reused += 1
            assert torch.equal(x, batch.pc1[b_i])
    assert reused > 0
    base = CONFIGS["tiny-t-centred"]
    cfg = replace(base, model=replace(base.model, window_offsets=window, centring=centring))
    torch.manual_seed(0)
    model = TemporalDiFF(cfg.model)
    calls = count_encoder_rows(monkeypatch, model)
    assert_same_training_step(model, cfg, batch, dataclasses.replace(batch, win_key=None, pair_key=None))
    valid = keys[keys >= 0].unique()
    own = batch.pair_key if centring == "source" else torch.cat([batch.pair_key, batch.pair_key + 1]).unique()
    to_encode = len(valid) - int(torch.isin(valid, own).sum()) + int((keys < 0).sum())
    pair_frames = 2 * 4 if centring == "source" else len(own)  # 'frame': each of the run's 5 frames once
    assert calls == [pair_frames] + [to_encode] * (to_encode > 0) + [2 * 4, 4 * 3]
    assert to_encode < len(valid) + int((keys < 0).sum())


def test_run_batches_are_refused_on_flot():
    with pytest.raises(ConfigError, match="run_batches"):
        from_dict({"name": "tiny", "method": "flot", "run_batches": True})


def test_window_frames_that_are_the_pairs_own_take_their_encodings(monkeypatch):
    """encode_shared with every window frame one of the pairs' own frames K: no encoder
    pass, and each frame gets the encoding of the pair whose frame it is."""
    torch.manual_seed(0)
    model = TemporalDiFF(CONFIGS["tiny-t-causal"].model)
    B, N, W = 3, 16, len(model.context)
    own_keys = torch.arange(B) + 10
    keys = own_keys[torch.randint(0, B, (B, W))]
    own = torch.randn(B, N, model.cfg.width)
    passes = []
    encoder = model.encoder.forward
    monkeypatch.setattr(model.encoder, "forward", lambda *a: passes.append(1) or encoder(*a))
    out = model.encode_shared(torch.randn(B, W, N, 3), torch.randn(B, W, N, 2), keys, (own_keys, own))
    assert not passes
    assert all(torch.equal(out[w][b], own[keys[b, w] - 10]) for w in range(W) for b in range(B))


def test_fixed_size_pairs_leave_the_dataset_they_are_given_as_it_is(shard_dir):
    """The window is asked of a copy (``ShardDataset.with_window``), not set on the caller's dataset."""
    ds = open_split(shard_dir, "train")
    pairs = FixedSizePairs(ds, 32, 0, window_offsets=(-1, 1), labels=True)
    assert ds.window_offsets == () and "window" not in ds[0]
    assert pairs.shards.window_offsets == (-1, 1) and "window" in pairs.shards[0]


def test_the_oracle_label_track_is_the_hand_built_track_on_the_annotation(shard_dir):
    """DiFF-T's track on the annotation's labels (the oracle row) starts where the hand-built
    part track on the same labels ends, so the row says what the predicted labels cost."""
    cfg = CONFIGS["tiny-t-causal"]
    torch.manual_seed(0)
    model = TemporalDiFF(cfg.model)
    ds = open_split(shard_dir, "test", window_offsets=cfg.model.window_offsets)
    oracle_start = TemporalPredictor(model, cfg, steps=0, oracle_labels=True)
    by_hand = PartTrack(cfg.model.window_offsets, cfg.model.parts, gain=cfg.model.track_gain)
    predicted = TemporalPredictor(model, cfg, steps=0)
    moved = 0.0
    for i in range(len(ds)):
        s = ds[i]
        assert np.allclose(oracle_start.predict(s), by_hand.predict(s), rtol=0, atol=1e-6)
        moved = max(moved, np.abs(predicted.predict(s) - by_hand.predict(s)).max())
    assert moved > 1e-4  # the untrained head's labels are not the annotation's
    oracle = TemporalPredictor(model, cfg, oracle_labels=True)
    assert oracle.name.endswith("[oracle: ground-truth part labels]") and oracle.name.startswith("DiFF-T")
    assert np.isfinite(oracle.predict(ds[0])).all()
    window = {o: {k: v for k, v in f.items() if k != "part"} for o, f in ds[0]["window"].items()}
    unlabelled = dict(ds[0], window=window)
    with pytest.raises(UserError, match="no part labels for the oracle track"):
        oracle.predict(unlabelled)


def test_the_track_condition_is_the_noise_free_track_and_trains(shard_dir, monkeypatch):
    """With ``track_condition`` the network is told the track start apart from the noisy
    state it integrates: the condition gets the noise-free track, the path starts from the
    track plus the start noise, and the embedding learns; at test time both are the track."""
    from diff_model.model import temporal

    cfg = from_dict({"name": "tiny-t-centred", "model": {"track_condition": True}, "sigma": 0.01})
    torch.manual_seed(0)
    model = TemporalDiFF(cfg.model)
    seen = {}
    condition, path = model.condition_window, temporal.sample_path

    def spy(enc, flow, ctx, track=None):
        seen.setdefault("tracks", []).append(track)
        return condition(enc, flow, ctx, track)

    monkeypatch.setattr(model, "condition_window", spy)
    monkeypatch.setattr(temporal, "sample_path", lambda s0, *a: seen.update(s0=s0) or path(s0, *a))
    pairs = FixedSizePairs(
        open_split(shard_dir, "train"), 32, seed=1, window_offsets=cfg.model.window_offsets, labels=True
    )
    batch = collate_pairs([pairs[i] for i in range(4)])
    torch.nn.init.normal_(model.decoder.head.weight, std=0.1)  # zero at init: nothing upstream would learn yet
    training_loss(model, batch, cfg, torch.Generator().manual_seed(0)).backward()
    noise = (seen["s0"] - seen["tracks"][0]).flatten()
    assert abs(noise.std().item() - cfg.sigma) < 0.2 * cfg.sigma and abs(noise.mean().item()) < 0.2 * cfg.sigma
    assert model.track_embedding[0].weight.grad.abs().sum() > 0
    ds = open_split(shard_dir, "test", window_offsets=cfg.model.window_offsets)
    start = TemporalPredictor(model, cfg, steps=0).predict(ds[0])
    flow = TemporalPredictor(model, cfg).predict(ds[0])
    assert np.isfinite(flow).all() and not np.allclose(flow, start)
    assert np.allclose(seen["tracks"][-1][0].numpy(), start, atol=1e-6)  # at test time: the start itself
    with pytest.raises(ConfigError, match="model.track_condition = True: only method 'diff-t'"):
        from_dict({"name": "tiny", "model": {"track_condition": True}})


def test_part_start_noise_moves_each_part_as_one_across_the_line_of_sight():
    """Hard assignments: every return of a part gets the tangential share of one draw,
    nothing along its line of sight; soft ones mix their parts' draws; the draws' spread
    is the std asked for."""
    g = torch.Generator().manual_seed(3)
    xyz = torch.tensor([[[0.0, 3.0, 0.1], [0.02, 3.1, 0.15], [0.5, 3.0, 1.0], [0.3, 2.9, 0.4]]])
    hard = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]])
    noise = part_start_noise(xyz, hard, 0.002, g)
    r = xyz / xyz.norm(dim=-1, keepdim=True)
    assert torch.allclose((noise * r).sum(-1), torch.zeros(1, 4), atol=1e-9)
    delta = torch.randn((1, 2, 3), generator=torch.Generator().manual_seed(3)) * 0.002  # the same draw
    for i, part in ((0, 0), (1, 0), (2, 1)):
        expected = delta[0, part] - (delta[0, part] @ r[0, i]) * r[0, i]
        assert torch.allclose(noise[0, i], expected, atol=1e-9)
    mixed = 0.5 * (delta[0, 0] + delta[0, 1])
    assert torch.allclose(noise[0, 3], mixed - (mixed @ r[0, 3]) * r[0, 3], atol=1e-9)
    many = part_start_noise(torch.tensor([[[0.0, 3.0, 0.0]]]).expand(4000, 1, 3), torch.ones(4000, 1, 1), 0.002, g)
    assert abs(many[..., 0].std().item() - 0.002) < 1e-4 and many[..., 1].abs().max() < 1e-9


def test_training_starts_from_the_track_plus_one_translation_per_part(shard_dir, monkeypatch):
    """With ``part_noise_m`` the training path starts from the track moved by the part
    noise of frame K's head weights; without it from the track itself; at test time from
    the track; and a two-frame method refuses the field."""
    from diff_model.model import temporal

    seen = {}
    path = temporal.sample_path
    monkeypatch.setattr(temporal, "sample_path", lambda s0, *a: seen.update(s0=s0) or path(s0, *a))
    monkeypatch.setattr(temporal, "part_start_noise", lambda xyz, w, std, g: seen.update(std=std) or xyz * 0 + 0.5)
    pairs = FixedSizePairs(open_split(shard_dir, "train"), 32, seed=1, window_offsets=(-1, 1), labels=True)
    batch = collate_pairs([pairs[i] for i in range(2)])
    starts = {}
    for noise in (0.0, 0.004):
        cfg = from_dict({"name": "tiny-t-causal", "model": {"window_offsets": [-1, 1]}, "part_noise_m": noise})
        torch.manual_seed(0)
        model = TemporalDiFF(cfg.model)
        seen.clear()
        training_loss(model, batch, cfg, torch.Generator().manual_seed(0))
        starts[noise] = seen["s0"]
    assert seen["std"] == 0.004
    assert torch.allclose(starts[0.004] - starts[0.0], torch.full_like(starts[0.0], 0.5))
    with pytest.raises(ConfigError, match="part_noise_m = 0.004: only method 'diff-t'"):
        from_dict({"name": "tiny", "part_noise_m": 0.004})
    with pytest.raises(ConfigError, match="part_noise_m = 0.004: needs the segmentation head"):
        from_dict(
            {
                "name": "tiny-t-causal",
                "model": {"parts": 0, "seg_hidden": 0, "track_gain": 0, "track_head": 0},
                "seg_weight": 0,
                "track_weight": 0,
                "part_noise_m": 0.004,
            }
        )


def test_the_named_temporal_configs_run_the_learned_track_to_the_papers_end_time():
    """Every named temporal config has the learned track and the paper's S_1 (validation chose both); the
    hand-built overrides take the learned head away, and a stopped model says so in its name."""
    temporal = {n: c for n, c in CONFIGS.items() if c.method == "diff-t"}
    assert len(temporal) == 9 and max(CONFIGS["tiny-t-centred-16"].model.window_offsets) == 8
    for cfg in temporal.values():
        assert cfg.model.track_head == TEMPORAL_TRACK_HIDDEN and cfg.track_weight == TEMPORAL_TRACK_WEIGHT > 0
    assert all(c.ode_end_time == 1.0 for c in CONFIGS.values())
    hand_built = from_dict({"name": "tiny-t-causal", **HAND_BUILT_TRACK})
    assert hand_built.model.track_head == 0 == hand_built.track_weight
    cfg = replace(CONFIGS["tiny-t-centred-16"], ode_end_time=0.25)
    model = TemporalDiFF(cfg.model)
    assert TemporalPredictor(model, cfg).name.endswith("(uses 7 future frames, 233 ms), ODE to t = 0.25")
    assert "ODE to t" not in TemporalPredictor(model, CONFIGS["tiny-t-centred-16"]).name
    assert "ODE to t" not in TemporalPredictor(model, cfg, steps=0).name  # the track start integrates nothing


@pytest.mark.parametrize("rotation", [False, True])
def test_the_learned_track_starts_as_the_hand_built_one_and_only_its_own_loss_trains_it(shard_dir, rotation):
    """``model.track_head``: a per-part velocity correction (with ``model.track_rotation``,
    and rotation) whose untrained last layer is zero, so that it starts as the hand-built
    track; the flow loss sees the start detached, and the start's own loss
    (``track_weight``) is what reaches the head, its rotation outputs too."""
    base = from_dict({"name": "tiny-t-causal", **HAND_BUILT_TRACK})
    model = {"track_head": 16, "track_rotation": rotation}
    cfg = from_dict({"name": "tiny-t-causal", "model": model, "track_weight": 1.0})
    torch.manual_seed(0)
    plain = TemporalDiFF(base.model)
    learned = TemporalDiFF(cfg.model)
    learned.load_state_dict(plain.state_dict(), strict=False)  # the same weights but the head's
    ds = open_split(shard_dir, "test", window_offsets=cfg.model.window_offsets)
    for i in (0, len(ds) - 1):
        a = TemporalPredictor(plain, base, steps=0).predict(ds[i])
        b = TemporalPredictor(learned, cfg, steps=0).predict(ds[i])
        assert np.array_equal(a, b)
    pairs = FixedSizePairs(
        open_split(shard_dir, "train"), 32, seed=1, window_offsets=cfg.model.window_offsets, labels=True
    )
    batch = collate_pairs([pairs[i] for i in range(4)])
    from diff_model.predict.methods import training_terms

    head = learned.part_velocity.net
    terms = training_terms(learned, batch, replace(cfg, track_weight=0.0), torch.Generator().manual_seed(0))
    terms.total.backward()
    assert head[-1].weight.grad is None or not head[-1].weight.grad.any()  # the flow loss does not train it
    learned.zero_grad()
    terms = training_terms(learned, batch, cfg, torch.Generator().manual_seed(0))
    assert set(terms.parts) == {"loss_flow", "loss_seg", "loss_track"} and terms.parts["loss_track"] > 0
    terms.total.backward()
    assert head[-1].weight.grad.abs().sum() > 0
    assert head[-1].weight.shape[0] == (6 if rotation else 3)
    assert head[-1].weight.grad[3:].abs().sum() > 0 if rotation else True
    for bad, words in (
        ({"model": {"track_head": 16}, "track_weight": 0.0}, "needs track_weight > 0"),
        ({"model": {"track_rotation": True, "track_head": 0}, "track_weight": 1.0}, "needs the learned track"),
        ({"model": {"track_head": 16, "track_gain": 0.0}, "track_weight": 1.0}, "needs the part-track start"),
    ):
        with pytest.raises(ConfigError, match=words):
            from_dict({"name": "tiny-t-causal", **bad})
    with pytest.raises(ConfigError, match="model.track_head = 16: only method 'diff-t'"):
        from_dict({"name": "tiny", "model": {"track_head": 16}})


def test_point_velocities_are_each_parts_rigid_motion_about_its_centroid():
    """A known twist per part (v_p, omega_p) gives every point of the part exactly
    v_p + omega_p x (x_i - c_p); soft weights mix the parts' motions; no rotation: sum_p w_ip v_p."""
    from diff_model.model.track import point_velocities

    gen = torch.Generator().manual_seed(3)
    xyz = torch.randn(1, 7, 3, generator=gen, dtype=torch.float64) + torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    part = torch.tensor([0, 0, 0, 1, 1, 1, 1])
    hard = torch.nn.functional.one_hot(part, 3).to(torch.float64)[None]  # part 2 holds no point
    v = torch.randn(1, 3, 3, generator=gen, dtype=torch.float64) * 0.01
    omega = torch.randn(1, 3, 3, generator=gen, dtype=torch.float64) * 0.1
    got = point_velocities(xyz, hard, v, omega)[0]
    for i, p in enumerate(part.tolist()):
        c = xyz[0, part == p].mean(0)
        assert torch.allclose(got[i], v[0, p] + torch.linalg.cross(omega[0, p], xyz[0, i] - c), atol=1e-12)
    assert torch.equal(point_velocities(xyz, hard, v), hard @ v)
    soft = torch.softmax(torch.randn(1, 7, 3, generator=gen, dtype=torch.float64), -1)
    mass = soft.sum(1)[0]
    centroids = (soft[0].T @ xyz[0]) / mass[:, None]
    want = torch.stack(
        [
            sum(soft[0, i, p] * (v[0, p] + torch.linalg.cross(omega[0, p], xyz[0, i] - centroids[p])) for p in range(3))
            for i in range(7)
        ]
    )
    assert torch.allclose(point_velocities(xyz, soft, v, omega)[0], want, atol=1e-12)
    # omega is the rotation vector of the part's motion over one frame, to first order: R (x - c) + c + v - x
    from scipy.spatial.transform import Rotation

    small = omega * 1e-3
    for i, p in enumerate(part.tolist()):
        c = xyz[0, part == p].mean(0)
        moved = torch.from_numpy(Rotation.from_rotvec(small[0, p].numpy()).apply((xyz[0, i] - c).numpy())) + c
        step = point_velocities(xyz, hard, v, small)[0, i]
        assert torch.allclose(moved + v[0, p] - xyz[0, i], step, atol=1e-9)


def test_relative_centroids_move_with_each_part_and_vanish_where_it_is_absent():
    from diff_model.model.track import relative_centroids

    x0 = torch.tensor([[[0.0, 0.0, 3.0], [0.2, 0.0, 3.0], [1.0, 1.0, 2.0]]], dtype=torch.float64)
    shift = torch.tensor([0.01, -0.02, 0.03], dtype=torch.float64)
    w0 = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    w1 = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)  # part 1 unseen in frame 1
    moved, mass = relative_centroids([x0, x0 + shift], [w0, w1], torch.ones(1, 2, dtype=torch.bool))
    expected0 = (x0[0, :3] + shift).mean(0) - x0[0, :2].mean(0)  # part 0 gains the third return in frame 1
    assert torch.allclose(moved[0, 0, 1], expected0) and not moved[0, :, 0].any()
    assert not moved[0, 1, 1].any() and mass[0].tolist() == [[2.0, 3.0], [1.0, 0.0]]
