"""Training where users train: the CUDA resume path and the per-rank device (simulated on
the CPU), run extension, the sample-based schedule, mixed precision, kernels' memory."""

import json
import shutil
import subprocess
import sys
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, ConfigError, RunOptions, validate
from diff_model.evaluation.intervals import VAL_PER_PAIR, epoch_mean, flattened
from diff_model.model import kan
from diff_model.model.network import DiFF
from diff_model.predict import methods
from diff_model.training import checkpoint, distributed, loop, schedule
from diff_model.training.loop import train
from mmflow_data.shards import ShardDataset
from tests.conftest import one_line_error, replace_dataset, torchrun_train, train_module_args


def _with_open_file_limit(soft: int, hard: int):
    import resource

    return lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


TINY = replace(CONFIGS["tiny"], max_train_samples=8)


@pytest.fixture
def fake_cuda(monkeypatch):
    """torch.cuda as on a machine with four GPUs; calls recorded."""
    calls = {"set_device": [], "cuda_rng": []}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: calls["set_device"].append(torch.device(d)))
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, d=None: calls["cuda_rng"].append((s, d)))
    return calls


@pytest.mark.slow
def test_resume_state_reaches_set_rng_state_on_the_cpu(shard_dir, tmp_path, monkeypatch, fake_cuda):
    loop.train(shard_dir, replace(TINY, epochs=1), tmp_path / "run", RunOptions(device="cpu", progress=False))
    seen_load, seen_rng = [], []
    real_load, real_set = torch.load, torch.set_rng_state
    monkeypatch.setattr(torch, "load", lambda *a, **k: seen_load.append(k) or real_load(*a, **k))
    monkeypatch.setattr(torch, "set_rng_state", lambda s: seen_rng.append(s) or real_set(s))
    saved = checkpoint.load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    saved["rng"]["cuda"] = torch.zeros(16, dtype=torch.uint8)  # as a CUDA run stores it
    checkpoint.set_rng_state(saved["rng"], torch.device("cuda", 1))
    assert seen_load[0]["map_location"] == "cpu" and seen_load[0]["weights_only"] is True
    assert seen_rng[0].device.type == "cpu" and seen_rng[0].dtype == torch.uint8
    ((state, dev),) = fake_cuda["cuda_rng"]
    assert state.device.type == "cpu" and dev == torch.device("cuda", 1)
    checkpoint.set_rng_state(saved["rng"], torch.device("cpu"))  # the CUDA state only where CUDA is in use
    assert len(fake_cuda["cuda_rng"]) == 1


def test_the_device_of_each_rank_follows_local_rank(fake_cuda, monkeypatch):
    assert [distributed.rank_device("auto", r) for r in range(4)] == [torch.device("cuda", r) for r in range(4)]
    assert fake_cuda["set_device"] == [torch.device("cuda", r) for r in range(4)]
    assert distributed.rank_device("cpu", 3) == torch.device("cpu")
    with pytest.raises(checkpoint.TrainingError, match="only 4 CUDA device"):
        distributed.resolve_device("cuda:7")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert distributed.process_group_backend(torch.device("cuda", 0)) == "nccl"
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")  # two processes per GPU: nccl would refuse
    assert distributed.process_group_backend(torch.device("cuda", 0)) == "gloo"
    assert distributed.process_group_backend(torch.device("cpu")) == "gloo"


def test_start_distributed_sets_the_device_before_the_group(fake_cuda, monkeypatch):
    order = []
    monkeypatch.setenv("WORLD_SIZE", "8")
    monkeypatch.setenv("LOCAL_RANK", "2")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: order.append(("device", torch.device(d))))
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(
        torch.distributed, "init_process_group", lambda backend, timeout: order.append(("group", backend, timeout))
    )
    monkeypatch.setattr(torch.distributed, "get_rank", lambda: 6)
    dist, dev = distributed.start_distributed("cuda")
    timeout = distributed.process_group_timeout()
    assert order == [("device", torch.device("cuda", 2)), ("group", "nccl", timeout)]
    assert dev == torch.device("cuda", 2) and dist == distributed.Distributed(6, 8, 2)


def test_cosine_schedule_over_samples():
    assert schedule.cosine_lr(1.0, 0, 100) == 1.0
    assert schedule.cosine_lr(1.0, 50, 100) == pytest.approx(0.5)
    assert schedule.cosine_lr(1.0, 100, 100) == pytest.approx(0.0, abs=1e-12)
    assert schedule.cosine_lr(1.0, 150, 100) == pytest.approx(0.0, abs=1e-12)  # never negative past the end


@pytest.mark.slow
def test_a_run_extends_with_more_epochs(shard_dir, tmp_path):
    run = tmp_path / "run"
    loop.train(shard_dir, replace(TINY, epochs=2), run, RunOptions(progress=False))
    before = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert before[-1]["lr"] == pytest.approx(0.0, abs=1e-12)  # the 2-epoch cosine ended
    last = loop.train(shard_dir, replace(TINY, epochs=4, log_every=3), run, RunOptions(progress=False), resume=True)
    log = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log] == [1, 2, 3, 4] and last["epochs_run"] == 2
    n = 8
    # after the extension the rate follows the 4-epoch cosine from the samples already seen
    assert log[2]["lr"] == pytest.approx(schedule.cosine_lr(TINY.lr, 3 * n, 4 * n))
    assert log[3]["lr"] == pytest.approx(0.0, abs=1e-12)
    assert checkpoint.load_checkpoint(run / "checkpoint.pt")["samples_seen"] == 4 * n
    with pytest.raises(checkpoint.TrainingError, match="model.width"):
        loop.train(
            shard_dir,
            replace(TINY, epochs=5, model=replace(TINY.model, width=32)),
            run,
            RunOptions(progress=False),
            resume=True,
        )
    with pytest.raises(checkpoint.TrainingError, match="batch_size"):
        loop.train(shard_dir, replace(TINY, epochs=5, batch_size=2), run, RunOptions(progress=False), resume=True)


@pytest.mark.slow
@pytest.mark.parametrize("kernels", ["eager", "cpp"])
def test_the_whole_network_trains_under_bfloat16_autocast(shard_dir, tmp_path, monkeypatch, kernels):
    monkeypatch.setenv("MMFLOW_KERNELS", kernels)
    run = tmp_path / "bf16"
    last = loop.train(shard_dir, replace(TINY, epochs=1), run, RunOptions(amp="bf16", progress=False))
    assert torch.isfinite(torch.tensor(last["loss"]))
    model, _ = checkpoint.model_from_checkpoint(run / "checkpoint.pt")
    init = methods.build_model(TINY).state_dict()
    trained = model.state_dict()
    assert all(v.dtype == torch.float32 for v in trained.values() if v.is_floating_point())
    assert any(not torch.equal(init[k], trained[k]) for k in init)
    with pytest.raises(checkpoint.TrainingError, match="fp16 needs CUDA"):
        loop.train(shard_dir, replace(TINY, epochs=1), tmp_path / "fp16", RunOptions(amp="fp16", progress=False))


def test_unfused_block_at_inference_is_blocked_and_equal(monkeypatch):

    torch.manual_seed(0)
    layer = kan.KANLayer(8, 8, "kan", 4)
    centre, ref = torch.randn(2, 50, 8), torch.randn(2, 40, 8)
    idx = torch.randint(0, 40, (2, 50, 6))
    with torch.no_grad():
        whole = layer.activate(centre.unsqueeze(2) + kan.gather(ref, idx)).max(dim=2).values
        monkeypatch.setattr(kan, "UNFUSED_BLOCK_BYTES", 2 * 6 * 8 * 4 * 7)  # blocks of 7 centres
        blocked = layer.activate_max_unfused(centre, ref, idx)
    assert torch.allclose(whole, blocked)


def _log(epe_per_epoch: list[list[float]]) -> list[dict]:
    """A metrics log whose validation pairs (two per subject, three subjects) score these EPEs."""
    subjects = ["a", "a", "b", "b", "c", "c"]
    return [
        {
            "epoch": e + 1,
            VAL_PER_PAIR: {
                "model": [{"sequence": s, "k": i, "epe3d_mm": v} for i, (s, v) in enumerate(zip(subjects, epes))]
            },
        }
        for e, epes in enumerate(epe_per_epoch)
    ]


def test_a_curve_is_flat_when_the_last_epochs_gain_holds_zero():
    falling = [[9.0] * 6, [6.0, 6.1, 5.9, 6.0, 6.2, 5.8], [3.0, 3.1, 2.9, 3.0, 3.2, 2.8]]
    assert not flattened(_log(falling), 1) and not flattened(_log(falling), 2)
    mixed = falling[:2] + [[5.0, 5.2, 6.5, 6.4, 5.9, 6.2]]  # one subject better, one worse: within the spread
    assert flattened(_log(mixed), 1) and not flattened(_log(mixed), 2)
    assert not flattened(_log(falling[:1]), 1) and not flattened(_log(mixed), 0)  # too few epochs; off


def test_a_wider_window_averages_out_one_noisy_epoch():
    # falling by 1 mm an epoch on every pair, except a lucky epoch 2 that dipped 2 mm further
    base = np.array([9.0, 9.1, 8.9, 9.0, 9.2, 8.8])
    noisy = [list(base - e - (2.0 if e == 1 else 0.0)) for e in range(4)]
    assert flattened(_log(noisy), 2)  # epoch 4 against the lucky epoch 2: reads as flat
    assert not flattened(_log(noisy), 2, window=2)  # epochs 3-4 against 1-2: still falling
    # and the other way: a flat curve whose epoch 3 was bad for subject c reads as flat only on the means
    bad_c = [list(base)] * 2 + [list(base + [0, 0, 0, 0, 2.0, 2.0]), list(base - 0.5)]
    assert not flattened(_log(bad_c), 2) and flattened(_log(bad_c), 2, window=2)
    assert not flattened(_log(noisy[:3]), 2, window=2)  # too few epochs: needs patience + window
    # the window mean against its own brute force: epochs 3-4 against 1-2, pair by pair
    flat = [list(base)] * 2 + [list(base + [0.4, -0.4, 0.3, -0.3, 0.2, -0.2])] * 2
    assert flattened(_log(flat), 2, window=2)
    pairs = [r["epe3d_mm"] for r in epoch_mean([_log(noisy)[e][VAL_PER_PAIR]["model"] for e in (2, 3)])]
    assert np.allclose(pairs, (np.array(noisy[2]) + np.array(noisy[3])) / 2)


@pytest.mark.slow
def test_training_stops_where_its_validation_curve_flattens(val_shards, tmp_path):
    # a learning rate of 1e-12 leaves the weights where they are: every epoch scores the same
    cfg = replace(TINY, epochs=6, lr=1e-12, val_split="val", val_max_samples=4, stop_when_flat=2)
    run = tmp_path / "run"
    last = loop.train(val_shards, cfg, run, RunOptions(progress=False))
    assert last["epoch"] == 3 and last["epochs_run"] == 3  # epochs 1 -> 3 gained nothing
    assert loop.is_finished(run, cfg) and not loop.is_finished(run, replace(cfg, stop_when_flat=0))
    again = loop.train(val_shards, cfg, run, RunOptions(progress=False), resume=True)
    assert again["epochs_run"] == 0  # a resumed run that had flattened trains no further
    with pytest.raises(ConfigError, match="stop_when_flat = 2: needs val_split"):
        validate(replace(cfg, val_split=None))


@pytest.mark.slow
def test_resume_is_exact(shard_dir, tmp_path):
    """On the CPU, whose kernels are deterministic: the same losses and weights as an
    uninterrupted run (on CUDA only with --deterministic; docs/training.md)."""
    cfg = replace(TINY, epochs=3, max_train_samples=8)
    train(shard_dir, cfg, tmp_path / "a", RunOptions(progress=False))
    train(shard_dir, cfg, tmp_path / "b", RunOptions(progress=False), stop_after_epoch=1)
    train(shard_dir, cfg, tmp_path / "b", RunOptions(progress=False), resume=True)
    la = [json.loads(x)["loss"] for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(x)["loss"] for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert len(la) == 3 and la == lb
    wa = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["model"]
    wb = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.slow
def test_torchrun_two_processes_hold_identical_weights(shard_dir, tmp_path):
    r = torchrun_train(
        shard_dir, {"name": "tiny", "epochs": 2, "max_train_samples": 8}, tmp_path / "ddp", 29533, tmp_path
    )
    assert r.returncode == 0, r.stderr[-3000:]
    log = [json.loads(x) for x in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    assert log[-1]["world_size"] == 2
    # every epoch, the ranks compared their weights element by element: identical
    assert [e["ranks_weight_spread"] for e in log] == [0.0, 0.0]
    # rank 0 alone writes TensorBoard events: one file for the run
    assert len(list((tmp_path / "ddp" / "tb").glob("events.out.tfevents.*"))) == 1
    w0 = torch.load(tmp_path / "ddp" / "checkpoint.pt", weights_only=True)["model"]
    init = DiFF(TINY.model).state_dict()
    assert any(not torch.equal(init[k], w0[k]) for k in w0)  # it trained


@pytest.mark.slow
def test_a_nonfinite_loss_stops_training_naming_the_samples(own_shards, tmp_path):
    shard = own_shards / "train" / "train" / "sequence_0.h5"
    with h5py.File(shard, "r+") as f:  # finite, as readers require, but its square overflows
        f["prior_radial"][:] = 3e38
    named = r"non-finite loss .* train/sequence_0@\d.*those of config 'tiny'; check these shards"
    with pytest.raises(Exception, match=named):
        train(
            own_shards, replace(CONFIGS["tiny"], epochs=1, batch_size=16), tmp_path / "run", RunOptions(progress=False)
        )


def test_a_nonfinite_loss_names_the_config_values_that_can_cause_it():
    from diff_model.training.loop import non_finite_cause

    tiny = CONFIGS["tiny"]
    assert "lr = 0.5 is the likely cause" in non_finite_cause(replace(tiny, lr=0.5))
    cause = non_finite_cause(replace(tiny, alpha=90.0, model=replace(tiny.model, power_scale=0.001)))
    assert cause.endswith("changed from config 'tiny': alpha = 90, model.power_scale = 0.001")
    assert "check these shards" in non_finite_cause(replace(tiny, epochs=3))  # not a scale


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_on_a_machine_without_it(shard_dir, tmp_path):
    one_line_error(
        CliRunner().invoke(
            dm,
            ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(tmp_path / "r"), "--device", "cuda"],
        ),
        "CUDA is not available",
    )
    one_line_error(
        CliRunner().invoke(
            dm,
            ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(tmp_path / "r"), "--device", "tpu"],
        ),
        "--device",
    )


def test_data_loader_workers_under_a_low_open_file_limit(shard_dir, tmp_path):
    """A hard limit of 20 is one line naming it (not a worker's traceback, nor a hang at
    32); a soft limit of 20 under a high hard one is raised, and the run trains."""
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"name": "tiny", "epochs": 1, "max_train_samples": 4, "num_workers": 2}))
    outcomes = []
    for soft, hard, out in ((20, 20, tmp_path / "hard"), (20, 4096, tmp_path / "soft")):
        r = subprocess.run(
            [sys.executable, *train_module_args(shard_dir, cfg, out)],
            preexec_fn=_with_open_file_limit(soft, hard),
            capture_output=True,
            text=True,
            timeout=300,
        )
        outcomes.append((r.returncode, r.stderr))
    (code, err), (soft_code, soft_err) = outcomes
    assert code == 2 and "Traceback" not in err, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("error: --num-workers 2: the open-file limit is 20"), err
    assert soft_code == 0 and (tmp_path / "soft" / "checkpoint.pt").is_file(), soft_err[-2000:]


@pytest.mark.slow
def test_a_nan_on_one_rank_stops_every_rank_with_one_line(shard_dir, tmp_path):
    """Under torchrun, the rank that meets a non-finite loss names its samples; the other
    stops with one line naming that rank, not with a gloo traceback."""

    shards = tmp_path / "shards"
    shutil.copytree(shard_dir, shards)
    train_pairs = ShardDataset(shards, "train").samples
    seed = CONFIGS["tiny"].seed
    perm = torch.randperm(len(train_pairs), generator=torch.Generator().manual_seed(seed)).tolist()
    first = {0: perm[0:4:2], 1: perm[1:4:2]}  # each rank's first batch of 2 (DistributedSampler, epoch 0)
    target = train_pairs[first[1][0]]
    frames_of_rank0 = {(train_pairs[i]["file"], train_pairs[i]["k"] + d) for i in first[0] for d in (0, 1)}
    assert (target["file"], target["k"]) not in frames_of_rank0
    with h5py.File(shards / target["file"], "r") as f:
        points, offset, ks = f["points"][()], f["frames/offset"][()], list(f["frames/k"][()])
    f_row = ks.index(target["k"])
    points[offset[f_row] : offset[f_row + 1]] = 3e38  # finite, but overflows: only rank 1's first batch meets it
    replace_dataset(shards / target["file"], "points", points)
    r = torchrun_train(shards, {"name": "tiny", "epochs": 1, "batch_size": 2}, tmp_path / "ddp", 29541, tmp_path)
    assert r.returncode != 0
    # the ranks share stderr: a rank's line may land behind the blanks that clear the other's progress bar
    lines = (line.lstrip(" ") for line in (r.stdout + r.stderr).splitlines())
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 2, r.stderr[-3000:]
    assert any("non-finite loss" in e and "on rank 1" in e for e in errors)
    assert any("rank 1 hit a non-finite loss" in e and "rank 0 stops" in e for e in errors)
    assert "gloo" not in r.stderr.lower() and "connection closed by peer" not in r.stderr.lower()


@pytest.mark.slow
def test_validation_metrics_land_in_the_log(val_shards, tmp_path):

    cfg = replace(CONFIGS["tiny"], epochs=2, max_train_samples=4, val_split="val", val_max_samples=3)
    train(val_shards, cfg, tmp_path / "run", RunOptions(progress=False))
    log = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(log) == 2
    for e in log:
        assert e["val_samples"] == 3 and e["val_epe3d_mm"] > 0 and e["val_doppler_epe3d_mm"] > 0
        assert e["val_point_p99_mm"] >= e["val_point_p95_mm"]


@pytest.mark.slow
def test_the_command_line_trains_two_frame_diff_on_run_batches(shard_dir, tmp_path, monkeypatch):
    """--run-batches reaches the trainer: every batch is one run, its frames encoded once."""
    frames = []
    encode_run = DiFF.encode_run
    monkeypatch.setattr(DiFF, "encode_run", lambda self, *a: frames.append(a[0].shape[0]) or encode_run(self, *a))
    out = tmp_path / "run"
    args = ["train", "--shards", str(shard_dir), "--config", "tiny", "--out", str(out), "--epochs", "1"]
    r = CliRunner().invoke(dm, args + ["--run-batches"])
    assert r.exit_code == 0, r.output
    assert frames and all(0 < n <= CONFIGS["tiny"].batch_size for n in frames)
    saved = torch.load(out / "checkpoint.pt", weights_only=True)
    assert saved["config"]["run_batches"] is True
