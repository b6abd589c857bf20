"""The GPU path, checked without a GPU: device placement on the meta device, a gradient
for every trainable parameter (DDP needs one), mixed precision's numerics under CPU
autocast (which casts matmul, einsum and bmm as CUDA does), and the CUDA-only choices
(device, loss scaler, backend, determinism) under a simulated CUDA."""

import ast
import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions, from_dict
from diff_model.data.batch import collate_pairs
from diff_model.data.pairs import FixedSizePairs, open_split
from diff_model.model import kan, kernels, neighbors, track
from diff_model.model.encoder import neighbour_kan_max
from diff_model.model.flot import FLOT
from diff_model.model.kan import KANLayer
from diff_model.predict import methods, predictors
from diff_model.training import checkpoint, distributed, loop
from pipelines.study.factors import factors_for
from pipelines.study.plan import BUDGET_TIMES
from tests.conftest import torchrun_train

REPO = Path(__file__).resolve().parents[2]
#: Points a cloud of the gradient and meta checks holds: enough for every kNN of the configs.
SMALL_CLOUD = 32


def training_batch(shards, cfg, device="cpu"):
    """Two training pairs of ``cfg``'s kind (window, labels) at SMALL_CLOUD points, on ``device``."""
    data = FixedSizePairs(
        open_split(shards, "train"), SMALL_CLOUD, 0, window_offsets=cfg.model.window_offsets, labels=cfg.seg_weight > 0
    )
    return collate_pairs([data[i] for i in range(2)]).to(device)


def parameters_without_gradient(shards, cfg) -> list[str]:
    """The trainable parameters of ``cfg``'s model that one training step leaves without a
    gradient (DDP, with find_unused_parameters off, stops at the second step on any)."""
    torch.manual_seed(0)
    model = methods.build_model(cfg)
    methods.model_loss(model, training_batch(shards, cfg), cfg, torch.Generator().manual_seed(0)).backward()
    return [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]


def study_settings():
    """(label, config) of every config, and of every study setting over the configs the
    studies run on (the two-frame 'cpu' and the temporal 'cpu-t-centred')."""
    out = [(name, cfg) for name, cfg in CONFIGS.items()]
    for base in ("cpu", "cpu-t-centred"):
        for factor, settings in factors_for(base).items():
            for label, overrides, _ in settings:
                fields = {k: v for k, v in overrides.items() if k != BUDGET_TIMES}  # a budget is not a field
                out.append((f"{base}: {factor}: {label}", from_dict({"name": base, **fields})))
    return out


@pytest.mark.parametrize("label,cfg", study_settings(), ids=[label for label, _ in study_settings()])
def test_every_trainable_parameter_gets_a_gradient(shard_dir, label, cfg):
    assert parameters_without_gradient(shard_dir, cfg) == [], label


def test_a_head_without_a_loss_is_frozen_and_trains_as_before(shard_dir):
    cfg = replace(CONFIGS["tiny-t-causal"], seg_weight=0.0)
    model = methods.build_model(cfg)
    assert not any(p.requires_grad for p in model.segment.parameters())
    assert all(p.requires_grad for n, p in model.named_parameters() if not n.startswith("segment."))


@pytest.mark.parametrize("name", list(CONFIGS))
def test_a_training_step_and_the_sampler_place_every_tensor_on_the_device(shard_dir, name, monkeypatch):
    """On the meta device a tensor made without ``device=`` lands on the CPU and the first
    op mixing the two fails: the check a CUDA run would make, without a GPU."""
    cfg = CONFIGS[name]
    with torch.device("meta"):
        model = methods.build_model(cfg)
    loss = methods.model_loss(model, training_batch(shard_dir, cfg, "meta"), cfg)
    loss.backward()
    assert loss.device.type == "meta"
    assert all(p.grad.device.type == "meta" for p in model.parameters() if p.requires_grad)
    if cfg.method == "flot":
        return
    flows = []
    sample_flow = predictors.sample_flow

    def recorded(*args, **kwargs):
        flows.append(sample_flow(*args, **kwargs))
        return torch.zeros(flows[-1].shape)  # the CPU copy a meta tensor cannot give

    monkeypatch.setattr(predictors, "sample_flow", recorded)
    ds = open_split(shard_dir, "test", window_offsets=cfg.model.window_offsets)
    methods.predictor_for(model.eval(), cfg, cfg.eval_prior, 2, torch.device("meta")).predict(ds[0])
    assert flows and flows[0].device.type == "meta" and flows[0].shape[-1] == 3


#: Tensor factories that make a tensor on the default device unless given ``device=``.
FACTORIES = {"zeros", "ones", "full", "empty", "arange", "tensor", "randn", "rand", "randint", "linspace", "eye"}
#: Calls made on purpose on the CPU (file, line text): the track baseline computes in
#: float64 NumPy-side, whatever the model's device.
CPU_ON_PURPOSE = {
    ("baselines.py", "offsets = torch.tensor([o for o, _, _ in frames], dtype=torch.float64)"),
    ("baselines.py", "v = ragged_part_velocities(offsets, xyz, weights, torch.ones(1, len(frames), dtype=torch.bool))"),
}


def factory_calls(tree: ast.AST):
    """The ``torch.<factory>(...)`` calls of a module outside ``__init__`` methods (those
    build parameters, which ``torch.device(...)`` and ``.to(device)`` place)."""
    skip = {
        id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and f.name == "__init__" for n in ast.walk(f)
    }
    for node in ast.walk(tree):
        if id(node) in skip or not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
            continue
        if node.func.attr in FACTORIES and getattr(node.func.value, "id", None) == "torch":
            yield node


def test_every_tensor_factory_in_the_model_code_names_its_device():
    bad = []
    paths = [*(REPO / "diff_model" / "model").glob("*.py"), REPO / "diff_model" / "flow_matching.py"]
    paths += (REPO / "diff_model" / "predict").glob("*.py")
    for path in paths:
        lines = path.read_text().splitlines()
        for node in factory_calls(ast.parse(path.read_text())):
            if not any(k.arg == "device" for k in node.keywords):
                if (path.name, lines[node.lineno - 1].strip()) not in CPU_ON_PURPOSE:
                    bad.append(f"{path.name}:{node.lineno}")
    assert not bad, f"tensor factories without device=: {bad}"


def test_the_cpp_kernels_refuse_a_tensor_argument_off_the_cpu():
    mod = kernels.cpp_extension()
    if mod is None:
        pytest.skip("no C++ toolchain here")
    q = torch.zeros(1, 4, 3)
    with pytest.raises(RuntimeError, match="knn_forward: argument 1 is on meta; it takes CPU tensors only"):
        mod.knn_forward(q, torch.zeros(1, 4, 3, device="meta"), 2)
    assert mod.knn_forward(q, q, 2).shape == (1, 4, 2)


# --- mixed precision's numerics, under CPU autocast ---------------------------------------------

#: Metres from the radar of the clouds below: where a person stands in mmBody.
RANGE_M = 3.5


def cloud_at_range(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.tensor([0.0, RANGE_M, 0.0]) + 0.3 * torch.randn(1, n, 3, generator=g)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_part_velocities_under_autocast_equal_float32(dtype):
    """8 frames of 400 returns at 3.5 m, 20 soft parts: the fit runs in float32 under
    autocast, so it gives float32's velocities (bf16's centroids were 5.7 mm off)."""
    g = torch.Generator().manual_seed(1)
    xyz = cloud_at_range(400, 0).expand(8, -1, -1) + 0.009 * torch.arange(8.0).view(8, 1, 1)
    weights = torch.softmax(torch.randn(1, 8, 400, 20, generator=g), dim=-1)
    offsets, valid = torch.arange(-6.0, 2.0), torch.ones(1, 8, dtype=torch.bool)
    exact = track.part_velocities(offsets, xyz[None], weights, valid)
    with torch.autocast("cpu", dtype=dtype):
        mixed = track.part_velocities(offsets, xyz[None], weights, valid)
    assert mixed.dtype == torch.float32
    assert float((mixed - exact).abs().max()) < 1e-6  # metres a frame


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_the_cost_volume_coordinate_term_keeps_a_millimetre_under_autocast(dtype):
    """W [f_i, f_j, x_j - x_i] at 3.5 m: the response to a 3 mm offset survives autocast
    (bf16's rounding of W x at 3.5 m, 0.0017, was larger than that response, 0.0011)."""
    torch.manual_seed(0)
    layer = KANLayer(2 * 8 + 3, 16, "mlp")
    x = cloud_at_range(64, 2)
    idx = torch.arange(64).view(1, 64, 1)
    f = torch.zeros(1, 64, 8)  # features off: only the coordinate term moves the output
    moved = x + torch.tensor([0.003, 0.0, 0.0])
    exact = neighbour_kan_max(layer, f, x, f, moved, idx) - neighbour_kan_max(layer, f, x, f, x, idx)
    with torch.autocast("cpu", dtype=dtype):
        mixed = neighbour_kan_max(layer, f, x, f, moved, idx) - neighbour_kan_max(layer, f, x, f, x, idx)
    assert float(exact.abs().max()) > 0.0
    assert float((mixed.float() - exact).abs().max()) < 0.05 * float(exact.abs().max())


def test_knn_by_distance_at_range_matches_the_exact_neighbours():
    """The cdist path (CUDA's) at 3.5 m finds the neighbours an exact search does."""
    q, r = cloud_at_range(300, 3) * 0.02 + torch.tensor([0, RANGE_M * 0.98, 0]), cloud_at_range(300, 4)
    r = r * 0.02 + torch.tensor([0, RANGE_M * 0.98, 0])  # a dense 6 mm cloud at 3.5 m
    exact = ((q.double()[:, :, None] - r.double()[:, None]) ** 2).sum(-1).topk(4, largest=False).indices
    with torch.autocast("cpu", dtype=torch.bfloat16):
        found = neighbors._knn_by_distance(q, r, 4, neighbors.CHUNK)
    assert torch.equal(found, exact)


def test_flot_in_fp16_with_an_isolated_point_keeps_finite_gradients():
    torch.manual_seed(0)
    net = FLOT(k=4, widths=(8, 8), sinkhorn_iters=3)
    xyz1 = cloud_at_range(24, 5) * 0.2 + torch.tensor([0, 0.8 * RANGE_M, 0])
    xyz1[0, 0] += torch.tensor([2.0, 0.0, 0.0])  # no target within 0.5 m
    xyz2 = xyz1 + 0.01
    xyz2[0, 0] -= torch.tensor([2.0, 0.0, 0.0])
    with torch.autocast("cpu", dtype=torch.float16):
        loss = net(xyz1, xyz2).float().abs().mean()
    loss.backward()
    assert math.isfinite(float(loss))
    assert all(bool(torch.isfinite(p.grad).all()) for p in net.parameters() if p.grad is not None)


# --- CUDA-only choices, under a simulated CUDA ---------------------------------------------------


@pytest.fixture
def fake_cuda(monkeypatch):
    """torch.cuda as on a machine with four GPUs; set_device calls recorded."""
    calls = {"set_device": []}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: calls["set_device"].append(torch.device(d)))
    return calls


def test_predict_one_frame_on_cuda_passes_the_device_on(run_dir, shard_dir, tmp_path, monkeypatch, fake_cuda):
    import diff_model.cli as cli

    seen = []
    load, make = cli.model_from_checkpoint, cli.predictor_for
    monkeypatch.setattr(cli, "model_from_checkpoint", lambda p, device="cpu": seen.append(device) or load(p))
    monkeypatch.setattr(
        cli, "predictor_for", lambda *a, device="cpu", **k: seen.append(device) or make(*a, device="cpu", **k)
    )
    shard = next((shard_dir / "test").rglob("*.h5"))
    r = CliRunner().invoke(
        dm,
        ["predict", "--ckpt", str(run_dir / "checkpoint.pt"), str(shard), "--frame", "0", "--device", "cuda"]
        + ["--out", str(tmp_path / "p.npy")],
    )
    assert r.exit_code == 0, r.output
    assert seen == [torch.device("cuda"), torch.device("cuda")]


def test_a_single_process_on_cuda_n_makes_it_the_current_device(fake_cuda, monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert distributed.start_distributed("cuda:2")[1] == torch.device("cuda", 2)
    assert distributed.start_distributed("cuda")[1] == torch.device("cuda", 0)
    assert fake_cuda["set_device"] == [torch.device("cuda", 2), torch.device("cuda", 0)]


def test_the_backend_follows_the_gpus_each_process_sees(fake_cuda, monkeypatch):
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    assert distributed.process_group_backend(torch.device("cuda", 0)) == "nccl"
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")
    assert distributed.process_group_backend(torch.device("cuda", 0)) == "gloo"  # two processes a GPU
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3")  # a launcher bound one GPU to each process
    assert distributed.process_group_backend(torch.device("cuda", 0)) == "nccl"
    monkeypatch.setenv(distributed.BACKEND_ENV, "gloo")
    assert distributed.process_group_backend(torch.device("cuda", 0)) == "gloo"
    monkeypatch.setenv(distributed.BACKEND_ENV, "mpi")
    with pytest.raises(checkpoint.TrainingError, match="expected nccl or gloo"):
        distributed.process_group_backend(torch.device("cuda", 0))


def test_the_process_group_waits_long_enough_for_rank_0_to_validate(monkeypatch):
    assert distributed.process_group_timeout().total_seconds() == distributed.PROCESS_GROUP_TIMEOUT_MIN * 60
    monkeypatch.setenv(distributed.TIMEOUT_ENV, "90")
    assert distributed.process_group_timeout().total_seconds() == 90 * 60
    monkeypatch.setenv(distributed.TIMEOUT_ENV, "soon")
    with pytest.raises(checkpoint.TrainingError, match="a positive number of minutes"):
        distributed.process_group_timeout()


def test_bf16_on_a_gpu_without_it_is_refused_in_one_line(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda d=None: "Tesla V100")
    with pytest.raises(checkpoint.TrainingError, match="Tesla V100 has no bfloat16 support"):
        loop._autocast(torch.device("cuda", 0), "bf16")


class CountingScaler(torch.amp.GradScaler):
    """An enabled loss scaler on the CPU (as fp16 on CUDA has), counting how many are made."""

    made = 0

    def __init__(self, *_):
        super().__init__("cpu", init_scale=1024.0, growth_interval=1)
        CountingScaler.made += 1


@pytest.mark.slow
def test_one_loss_scaler_a_run_and_its_scale_in_the_checkpoint(shard_dir, tmp_path, monkeypatch):
    CountingScaler.made = 0
    monkeypatch.setattr(loop, "make_scaler", lambda dev, amp: CountingScaler())
    cfg = replace(CONFIGS["tiny"], epochs=2, max_train_samples=8)
    loop.train(shard_dir, cfg, tmp_path / "run", RunOptions(progress=False), stop_after_epoch=1)
    saved = checkpoint.load_checkpoint(tmp_path / "run" / "checkpoint.pt")["scaler"]
    steps = checkpoint.load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"]
    assert CountingScaler.made == 1
    assert saved["scale"] == 1024.0 * 2**steps  # grown every step (growth_interval 1), never reset
    restored = []
    monkeypatch.setattr(
        checkpoint, "restore_scaler", lambda ck, scaler, s: restored.append(s) or scaler.load_state_dict(s)
    )
    loop.train(shard_dir, cfg, tmp_path / "run", RunOptions(progress=False), resume=True)
    assert restored == [saved]
    final = checkpoint.load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert final["scaler"]["scale"] == 1024.0 * 2 ** final["step"]


def test_a_checkpoint_scale_that_is_not_one_is_refused(tmp_path):
    scaler = torch.amp.GradScaler("cpu")
    with pytest.raises(checkpoint.TrainingError, match="loss scale is -1.0"):
        checkpoint.restore_scaler(tmp_path / "c.pt", scaler, {"scale": -1.0, "_growth_tracker": 0})
    checkpoint.restore_scaler(tmp_path / "c.pt", scaler, {})  # a checkpoint of a run without loss scaling


def test_deterministic_turns_torchs_deterministic_algorithms_on_for_the_run(monkeypatch):
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    assert not torch.are_deterministic_algorithms_enabled()
    with loop.deterministic_algorithms():
        assert torch.are_deterministic_algorithms_enabled()
        assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == loop.CUBLAS_DETERMINISTIC_WORKSPACE
    assert not torch.are_deterministic_algorithms_enabled()


def test_an_op_without_a_deterministic_kernel_is_one_line():
    with pytest.raises(checkpoint.TrainingError, match="--deterministic: scatter_add_cuda_kernel has no"):
        with loop.nondeterminism_named():
            raise RuntimeError("scatter_add_cuda_kernel does not have a deterministic implementation, but you set")


def test_a_compiled_kernel_error_after_its_first_run_is_not_swallowed(monkeypatch):
    calls = []

    def flaky(*args):
        calls.append(1)
        if len(calls) > 1:
            raise RuntimeError("CUDA error: device-side assert triggered")
        return kan._EAGER["forward"](*args)

    monkeypatch.setenv("MMFLOW_KERNELS", "compiled")
    monkeypatch.setitem(kan._COMPILED, "forward", flaky)
    monkeypatch.setattr(kan, "_PROVEN", set())
    x, a, b, w = torch.randn(4, 8), torch.randn(2, 6), torch.randn(2, 4), torch.randn(2)
    kan._call("forward", x, a, b, w)
    with pytest.raises(RuntimeError, match="device-side assert"):
        kan._call("forward", x, a, b, w)


def test_a_compiled_kernel_that_fails_at_its_first_call_falls_back_with_a_warning(monkeypatch):
    def broken(*args):
        raise RuntimeError("no working C compiler")

    monkeypatch.setenv("MMFLOW_KERNELS", "compiled")
    monkeypatch.setitem(kan._COMPILED, "forward", broken)
    monkeypatch.setattr(kan, "_PROVEN", set())
    x, a, b, w = torch.randn(4, 8), torch.randn(2, 6), torch.randn(2, 4), torch.randn(2)
    with pytest.warns(UserWarning, match="no working C compiler"):
        out = kan._call("forward", x, a, b, w)
    assert torch.equal(out, kan._EAGER["forward"](x, a, b, w))
    assert kan._COMPILED["forward"] is kan._EAGER["forward"]


# --- torchrun, 2 CPU ranks ------------------------------------------------------------------------


@pytest.mark.slow
def test_a_head_without_a_loss_trains_under_ddp(shard_dir, tmp_path):
    config = {"name": "tiny-t-causal", "epochs": 1, "max_train_samples": 8, "batch_size": 2, "seg_weight": 0.0}
    r = torchrun_train(shard_dir, config, tmp_path / "ddp", 29545, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    # rank 0 alone reports: the effective batch once at the start, the final line once
    assert r.stdout.count("data parallel over 2 processes: 2 x batch_size 2 = 4 pairs a step") == 1, r.stdout
    assert r.stdout.count("trained to epoch 1") == 1, r.stdout


@pytest.mark.slow
def test_a_rank_that_cannot_see_the_checkpoint_stops_every_rank_in_one_line(shard_dir, tmp_path):
    run = tmp_path / "ddp"
    config = {"name": "tiny", "epochs": 2, "max_train_samples": 8}
    loop.train(shard_dir, from_dict(config), run, RunOptions(progress=False), stop_after_epoch=1)
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(config))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MMFLOW_HIDE_CHECKPOINT_FROM_RANK": "1"}
    r = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29549"]
        + [str(REPO / "tests" / "scripts" / "rank_without_checkpoint.py")]
        + ["train", "--shards", str(shard_dir), "--config", str(cfg), "--out", str(run), "--device", "cpu"]
        + ["--resume"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode != 0
    lines = [line.lstrip(" ") for line in (r.stdout + r.stderr).splitlines()]
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 2 and errors[0] == errors[1], r.stderr[-3000:]
    assert "rank 1 resumed from no checkpoint (a new run), rank 0 from epoch 1" in errors[0]
    assert not any(line.startswith("Traceback") for line in r.stderr.splitlines()[:1])
    assert checkpoint.load_checkpoint(run / "checkpoint.pt")["epoch"] == 1  # nothing overwritten
