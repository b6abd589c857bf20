import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from diff_model.cli import main as dm
from diff_model.config import CONFIGS, RunOptions, load_config
from diff_model.data.batch import PairBatch, collate_pairs
from diff_model.data.pairs import FixedSizePairs, open_split
from diff_model.evaluation.metrics import aggregate, scene_flow_metrics
from diff_model.flow_matching import StartSpec, flow_matching_loss, rectified_path, start_state
from diff_model.model import kan
from diff_model.model.encoder import neighbour_kan_max
from diff_model.model.kernels import build_name
from diff_model.model.neighbors import gather, knn
from diff_model.model.network import DiFF, normalise_features, sample_flow
from diff_model.predict.predictors import method_label
from diff_model.training.checkpoint import model_from_checkpoint
from diff_model.training.loop import train
from tests.conftest import torchrun_train

TINY = CONFIGS["tiny"]


def _coeffs(dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(*s, generator=g, dtype=dtype, requires_grad=True) for s in ((8, 6), (8, 4), (8,))]


def test_rational_gradcheck_float64():
    x = torch.randn(5, 16, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(kan._RationalFn.apply, (x, *_coeffs()))


def test_rational_matches_reference_values_and_grads():
    x = torch.randn(40, 32, requires_grad=True)
    a, b, w = [c.detach().float().requires_grad_() for c in _coeffs()]
    y = kan.rational(x, a, b, w)
    g = torch.randn_like(y)
    grads = torch.autograd.grad(y, (x, a, b, w), g)
    y_ref = kan.rational_reference(x, a, b, w)
    grads_ref = torch.autograd.grad(y_ref, (x, a, b, w), g)
    assert (y - y_ref).abs().max() < 1e-5
    for p, r in zip(grads, grads_ref):
        assert torch.allclose(p, r, rtol=1e-4, atol=1e-4)


def test_kernel_build_name_follows_source_and_flags():
    """Two checkouts with different kernels keep separate cached builds: the name changes
    with the source and with the flags, and only with them."""
    base = build_name("int f();", ["-O3"])
    assert base == build_name("int f();", ["-O3"])
    assert base.startswith("mmflow_kan_cpu_")
    assert base != build_name("int g();", ["-O3"])
    assert base != build_name("int f();", ["-O2"])


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["compiled", "cpp"])
def test_fast_kernels_equal_reference(monkeypatch, backend):
    monkeypatch.setenv("MMFLOW_KERNELS", backend)
    if backend == "cpp":
        assert kan.cpp_extension() is not None, "the C++ kernel must build on this machine"
    kan._COMPILED.clear()
    try:
        x = (torch.randn(333, 16) * 2).requires_grad_()
        a, b, w = [c.detach().float().mul(0.3).requires_grad_() for c in _coeffs(seed=3)]
        assert kan.backend_for(x) == backend
        y = kan.rational(x, a, b, w)
        g = torch.randn_like(y)
        grads = torch.autograd.grad(y, (x, a, b, w), g)
        xr = x.detach().requires_grad_()
        ref = kan.rational_reference(xr, a, b, w)
        grads_ref = torch.autograd.grad(ref, (xr, a, b, w), g)
        assert (y - ref).abs().max() <= 1e-5 * max(1.0, ref.abs().max().item())
        for p, r in zip(grads, grads_ref):
            assert (p - r).abs().max() <= 1e-4 * max(1.0, r.abs().max().item())
        x64 = torch.randn(6, 16, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(kan._RationalFn.apply, (x64, *_coeffs()))
    finally:
        kan._COMPILED.clear()


def test_rational_computes_in_float32_for_half_inputs():
    x = torch.full((4, 8), 12.0, dtype=torch.float16)  # x^5 = 248832 overflows float16
    a = torch.zeros(8, 6)
    a[:, 1], a[:, 5] = 1.0, 1e-4
    b = torch.zeros(8, 4)
    b[:, 0] = 0.1
    w = torch.ones(8)
    out = kan.rational(x, a, b, w)
    assert out.dtype == torch.float16 and torch.isfinite(out).all()
    assert torch.allclose(out.float(), kan.rational(x.float(), a, b, w), rtol=1e-3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.isfinite(kan.rational(x.bfloat16(), a, b, w)).all()


def test_rational_starts_as_silu():
    r = kan.Rational(16)
    x = torch.randn(10, 16)
    assert torch.allclose(r(x), torch.nn.functional.silu(x))


@pytest.mark.parametrize("n,m", [(37, 53), (5, 3), (200, 64)])
def test_variable_sizes_at_inference(n, m):
    torch.manual_seed(0)
    model = DiFF(TINY.model).eval()
    torch.nn.init.normal_(model.decoder.head.weight, std=0.5)  # an untrained head is zero: s0 would come back
    p1, p2 = torch.randn(1, n, 3), torch.randn(1, m, 3)
    f1, f2 = torch.randn(1, n, 2), torch.randn(1, m, 2)
    out = sample_flow(model, PairBatch(p1, p2, f1, f2), torch.zeros(1, n, 3), steps=3)
    assert out.shape == (1, n, 3) and torch.isfinite(out).all()
    assert out.abs().max() > 1e-4  # the field moved the state
    # the sampler is the Euler integration of the full forward pass over the same clouds
    s = torch.zeros(1, n, 3)
    with torch.no_grad():
        for i in range(3):
            t = torch.full((1,), i / 3)
            s = s + model(PairBatch(p1, p2, f1, f2), s, t, torch.zeros(1, n, 3)) / 3
    # the sampler conditions on c_0 from S_0 (zeros here), as the forward pass above does
    assert torch.allclose(out, s, atol=1e-5)


def test_static_and_mlp_variants_differ_where_they_should(shard_dir):
    """MLP layers hold no rational activation; static conditioning computes the cost
    volume from S_0, so its loss does not depend on where S_t is on the path, while the
    dynamic one's does."""

    assert not any(isinstance(x, kan.Rational) for x in DiFF(replace(TINY.model, activation="mlp")).modules())
    assert any(isinstance(x, kan.Rational) for x in DiFF(TINY.model).modules())
    data = FixedSizePairs(open_split(shard_dir, "train"), 64, 0)
    batch = collate_pairs([data[i] for i in range(2)])
    calls = []
    for conditioning in ("static", "dynamic"):
        cfg = replace(TINY, model=replace(TINY.model, conditioning=conditioning))
        torch.manual_seed(0)
        net = DiFF(cfg.model)
        seen = []
        net.cost.register_forward_hook(lambda mod, args, out: seen.append(args[4].clone()))
        flow_matching_loss(net, batch, StartSpec.of(cfg), conditioning == "dynamic", torch.Generator().manual_seed(1))
        calls.append(seen[0])
    # the loss's own draws, repeated: S_0 from the start spec, then t per pair; S_t on the rectified path
    g = torch.Generator().manual_seed(1)
    s0 = start_state(StartSpec.of(cfg), batch.prior_doppler, batch.prior_radial, g, xyz=batch.pc1)
    t = torch.rand(batch.size, generator=g)
    s_t = rectified_path(s0, batch.flow, t).s_t
    assert torch.allclose(calls[0], s0, atol=1e-7)  # static: the cost volume saw S_0 itself
    assert torch.allclose(calls[1], s_t, atol=1e-7)  # dynamic: S_t
    assert (calls[1] - calls[0]).abs().max() > 1e-4


def test_metrics_hand_computed():
    gt = np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 1.0], [0.0, 0.0, 0.0]])
    pred = gt + np.array([[0.02, 0, 0], [0, 0.04, 0], [0.04, 0, 0], [0, 0.06, 0]])
    m = scene_flow_metrics(pred, gt)
    assert m["epe3d_mm"] == pytest.approx(40.0)
    # strict: 0.02 m ok; 0.04 m no (rel 40 %); 0.04 m on |gt| = 1 m is rel 4 % -> no; 0.06 no
    assert m["acc3d_strict"] == pytest.approx(25.0)
    # relax: 0.02, 0.04 ok; 0.04 with rel 4 % ok; 0.06 no
    assert m["acc3d_relax"] == pytest.approx(75.0)
    agg = aggregate([m, scene_flow_metrics(gt, gt), scene_flow_metrics(gt + 0.005, gt)], [2.0, 4.0, 6.0])
    assert agg["epe3d_mm"] == pytest.approx((40.0 + 0.0 + 1000 * np.sqrt(3) * 0.005) / 3)
    assert agg["epe3d_distribution"] == {
        "0-1 mm": pytest.approx(100 / 3),
        "1-10 mm": pytest.approx(100 / 3),
        "10-100 mm": pytest.approx(100 / 3),
        "100-1000 mm": 0.0,
        ">1000 mm": 0.0,
    }
    assert agg["time_ms"] == 4.0


@pytest.mark.slow
def test_resume_is_exact(shard_dir, tmp_path):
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
    w0 = torch.load(tmp_path / "ddp" / "checkpoint.pt", weights_only=True)["model"]
    init = DiFF(TINY.model).state_dict()
    assert any(not torch.equal(init[k], w0[k]) for k in w0)  # it trained


@pytest.mark.slow
def test_eval_cli_and_errors(shard_dir, tmp_path):
    cfg = replace(TINY, epochs=1, max_train_samples=4)
    train(shard_dir, cfg, tmp_path / "run", RunOptions(progress=False))
    ck = tmp_path / "run" / "checkpoint.pt"
    r = CliRunner().invoke(
        dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(ck), "--steps", "2", "--gt-confidence"]
    )
    assert r.exit_code == 0, r.output
    assert "| DiFF |" in r.output and "| zero |" in r.output and "oracle" not in r.output
    assert "| bound <= 2 mm (trusted) |" in r.output and "| label margin < 2 cm (mislabel-prone) |" in r.output
    m = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())
    assert m["methods"]["zero"]["aggregate"]["samples"] == 7
    assert set(m["methods"]["DiFF"]["aggregate"]["gt_confidence"]) == set(
        m["methods"]["zero"]["aggregate"]["gt_confidence"]
    )
    oracle = ["--steps", "1", "--prior", "radial_gt", "--baselines", ""]
    r = CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(ck), *oracle])
    assert "oracle radial prior" in r.output
    # a checkpoint that does not fit the config
    with pytest.raises(ValueError, match="does not fit the config"):
        model_from_checkpoint(ck, replace(TINY, model=replace(TINY.model, width=32)))
    resume = ["--config", "tiny", "--out", str(tmp_path / "run"), "--resume", "--seed", "5"]
    r = CliRunner().invoke(dm, ["train", "--shards", str(shard_dir), *resume])
    assert r.exit_code != 0 and "cannot resume with another seed" in r.output and "Traceback" not in r.output
    # an empty split
    r = CliRunner().invoke(dm, ["eval", "--shards", str(shard_dir), "--ckpt", str(ck), "--split", "val"])
    assert r.exit_code != 0 and "no samples" in r.output
    # unknown schema version

    bad = tmp_path / "bad"
    shutil.copytree(shard_dir, bad)
    idx = json.loads((bad / "index.json").read_text())
    idx["schema_version"] = 7
    (bad / "index.json").write_text(json.dumps(idx))
    r = CliRunner().invoke(dm, ["eval", "--shards", str(bad), "--ckpt", str(ck)])
    assert r.exit_code != 0 and "schema version 7" in r.output
    # predict
    shard = next((shard_dir / "test").rglob("*.h5"))
    r = CliRunner().invoke(
        dm, ["predict", "--ckpt", str(ck), str(shard), "--frame", "2", "--steps", "2", "--out", str(tmp_path / "p.npy")]
    )
    assert r.exit_code == 0, r.output
    assert np.load(tmp_path / "p.npy").shape[1] == 3


def test_oracle_label():
    assert "oracle" in method_label("DiFF", "radial_gt") and method_label("DiFF", "doppler") == "DiFF"


def test_load_config_overrides():
    c = load_config("paper", epochs=3, model_activation="mlp")
    assert c.epochs == 3 and c.model.activation == "mlp" and c.batch_size == 16 and c.lr == 1e-3
    with pytest.raises(ValueError, match="no such config"):
        load_config("nope")


def test_augmentation_keeps_radar_geometry(shard_dir):

    plain = FixedSizePairs(open_split(shard_dir, "train"), 64, seed=1)
    aug = FixedSizePairs(open_split(shard_dir, "train"), 64, seed=1, augment=True)
    a, b = plain[2], aug[2]
    assert not torch.allclose(a["pc1"], b["pc1"])
    for s in (a, b):
        r = s["pc1"] / s["pc1"].norm(dim=-1, keepdim=True)
        # the measured prior stays along the line of sight with the recorded velocity
        assert torch.allclose((s["prior_doppler"] * r).sum(-1), s["feat1"][:, 0] / 30.0, atol=1e-6)
        rad = (s["flow"] * r).sum(-1, keepdim=True) * r
        assert torch.allclose(rad, s["prior_radial"], atol=1e-6)
    assert torch.allclose(a["pc1"].norm(dim=-1), b["pc1"].norm(dim=-1), atol=1e-5)  # ranges unchanged


def test_neighbour_kan_equals_the_concatenated_layer():

    torch.manual_seed(0)
    layer = kan.KANLayer(2 * 8 + 3, 16, groups=4)
    with torch.no_grad():
        layer.act.w.fill_(0.7)
    x1, x2 = torch.randn(2, 30, 3), torch.randn(2, 25, 3)
    f1, f2 = torch.randn(2, 30, 8), torch.randn(2, 25, 8)
    idx = knn(x1, x2, 5)
    nb = gather(f2, idx)
    full = layer(torch.cat([f1.unsqueeze(2).expand_as(nb), nb, gather(x2, idx) - x1.unsqueeze(2)], dim=-1))
    assert torch.allclose(neighbour_kan_max(layer, f1, x1, f2, x2, idx), full.max(dim=2).values, atol=1e-5)


def _neighbour_layer(C, G, seed=0):
    torch.manual_seed(seed)
    layer = kan.KANLayer(C, C, groups=G)
    with torch.no_grad():
        layer.act.w.fill_(0.7)
        layer.act.a.normal_(0, 0.3)
        layer.act.b.normal_(0, 0.3)
        layer.norm.weight.normal_(1, 0.2)
        layer.norm.bias.normal_(0, 0.2)
    return layer


@pytest.mark.parametrize("C,G,k", [(16, 4, 5), (64, 8, 24), (24, 8, 1)])
def test_fused_neighbour_block_equals_unfused(monkeypatch, C, G, k):
    """The C++ LayerNorm-rational-max kernel against gather + LayerNorm + rational + max,
    values and every gradient, with N != M and a batch of 3."""

    assert kan.cpp_extension() is not None, "the C++ kernel must build on this machine"
    layer = _neighbour_layer(C, G)
    centre = torch.randn(3, 40, C, requires_grad=True)
    ref = torch.randn(3, 33, C, requires_grad=True)
    idx = knn(torch.randn(3, 40, 3), torch.randn(3, 33, 3), k)
    params = [centre, ref, layer.norm.weight, layer.norm.bias, layer.act.a, layer.act.b, layer.act.w]
    g = torch.randn(3, 40, C)
    results = {}
    for backend in ("eager", "cpp"):
        monkeypatch.setenv("MMFLOW_KERNELS", backend)
        y = layer.activate_max(centre, ref, idx)
        results[backend] = (y, torch.autograd.grad(y, params, g))
    (y_ref, g_ref), (y, grads) = results["eager"], results["cpp"]
    assert (y - y_ref).abs().max() <= 1e-5 * max(1.0, y_ref.abs().max().item())
    for p, r in zip(grads, g_ref):
        assert (p - r).abs().max() <= 1e-4 * max(1.0, r.abs().max().item())


@pytest.mark.slow
def test_fused_neighbour_block_gradcheck_float64():

    assert kan.cpp_extension() is not None
    torch.manual_seed(1)
    C, G = 8, 4
    centre = torch.randn(2, 7, C, dtype=torch.float64, requires_grad=True)
    ref = torch.randn(2, 6, C, dtype=torch.float64, requires_grad=True)
    idx = knn(torch.randn(2, 7, 3), torch.randn(2, 6, 3), 3)
    affine = torch.stack((1 + 0.2 * torch.randn(C, dtype=torch.float64), 0.2 * torch.randn(C, dtype=torch.float64)))
    affine.requires_grad_()  # the layer norm's weight and bias
    a, b, w = [c.detach().mul(0.3).requires_grad_() for c in _coeffs(torch.float64, seed=2)]
    a, b, w = a[:G], b[:G], w[:G]

    def fn(*t):
        return kan._NeighbourMaxFn.apply(t[0], t[1], idx, *t[2:], 1e-5)

    assert torch.autograd.gradcheck(fn, (centre, ref, affine, a, b, w))
    bad = idx.clone()
    bad[0, 0, 0] = 6  # ref has 6 rows
    with pytest.raises(RuntimeError, match="out of range"):
        kan._NeighbourMaxFn.apply(centre, ref, bad, affine, a, b, w, 1e-5)


def _lively(net: DiFF, head_std: float) -> DiFF:
    """``net`` with its rationals away from SiLU (w = 0.5) and a non-zero head, so that
    every kernel's part of the output shows."""
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, kan.Rational):
                m.w.fill_(0.5)
        net.decoder.head.weight.normal_(0, head_std)
    return net


def test_diff_forward_and_grads_equal_across_kernels(monkeypatch):
    """The whole network, fused C++ kernels against the eager reference."""
    torch.manual_seed(0)
    net = _lively(DiFF(replace(TINY.model, width=32, cost_width=32, rational_groups=8)), 0.1)
    p1 = torch.randn(2, 48, 3)
    p2 = p1 + 0.02 * torch.randn(2, 48, 3)
    f = torch.randn(2, 48, 2)
    s = 0.01 * torch.randn(2, 48, 3)
    t = torch.rand(2)
    out = {}
    for backend in ("eager", "cpp"):
        monkeypatch.setenv("MMFLOW_KERNELS", backend)
        v = net(PairBatch(p1, p2, f, f), s, t)
        out[backend] = (v, torch.autograd.grad(v.square().sum(), list(net.parameters())))
    assert torch.allclose(out["cpp"][0], out["eager"][0], rtol=1e-4, atol=1e-6)
    for p, r in zip(out["cpp"][1], out["eager"][1]):
        assert (p - r).abs().max() <= 1e-3 * max(1.0, r.abs().max().item())


def test_sample_flow_equals_the_plain_euler_loop():
    """The sampler's caches (encoder, c_0, the decoder's folded first layer, the time
    terms) change nothing: the plain loop v(S_t, t, c_0) gives the same flow."""
    torch.manual_seed(0)
    net = DiFF(TINY.model).eval()
    with torch.no_grad():
        net.decoder.head.weight.normal_(0, 0.3)
        net.decoder.head.bias.normal_(0, 0.1)
    p1 = torch.randn(2, 40, 3)
    p2 = p1 + 0.02 * torch.randn(2, 40, 3)
    f = torch.randn(2, 40, 2)
    s0 = 0.01 * torch.randn(2, 40, 3)
    steps = 4
    with torch.no_grad():
        fn = normalise_features(f, net.cfg)
        c0 = net.condition(net.encode(p1, p2, fn, fn), s0)
        s = s0
        for i in range(steps):
            s = s + net.velocity(c0, s, torch.full((2,), i / steps)) / steps
        fast = sample_flow(net, PairBatch(p1, p2, f, f), s0, steps)
    assert (s - s0).abs().max() > 1e-3  # the field is not trivially zero
    assert torch.allclose(fast, s, atol=1e-6)


@pytest.mark.parametrize("dtype,m,n", [(torch.float32, 5, 4), (torch.float32, 3, 2), (torch.float64, 5, 4)])
def test_inference_row_kernels_equal_the_ops(monkeypatch, dtype, m, n):
    """The inference-only C++ row kernels (LayerNorm + rational, linear + SiLU) against
    the plain ops, at the compiled degrees (5, 4), at runtime degrees and in float64; with
    gradients recorded, the ops run (and the gradients flow)."""
    assert kan.cpp_extension() is not None
    torch.manual_seed(0)
    layer = kan.KANLayer(24, 32, "kan", 8, m, n).to(dtype)
    lin = torch.nn.Linear(3, 40).to(dtype)
    with torch.no_grad():
        for t in (layer.norm.weight, layer.norm.bias, layer.act.a, layer.act.b, layer.act.w):
            t.normal_(0, 0.5)
    h, x = 3 * torch.randn(2, 37, 32, dtype=dtype), torch.randn(2, 37, 3, dtype=dtype)
    with torch.no_grad():
        monkeypatch.setenv("MMFLOW_KERNELS", "eager")
        ref_act, ref_silu = layer.activate(h), torch.nn.functional.silu(lin(x))
        monkeypatch.setenv("MMFLOW_KERNELS", "cpp")
        assert kan.inference_fast_path(h)
        act, silu = layer.activate(h), kan.linear_silu(lin, x)
    assert act.dtype == dtype and silu.shape == (2, 37, 40)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    assert (act - ref_act).abs().max() <= tol * max(1.0, ref_act.abs().max().item())
    assert (silu - ref_silu).abs().max() <= tol * max(1.0, ref_silu.abs().max().item())
    mod = kan.cpp_extension()
    with pytest.raises(RuntimeError, match="C >= 1"):  # refused, not a division by zero
        mod.norm_rational_forward(
            torch.zeros(3, 0), torch.ones(0), torch.zeros(0), *_coeffs(torch.float32)[:2], torch.zeros(8), 1e-5
        )
    with pytest.raises(RuntimeError, match="K must be at least 1"):
        mod.linear_silu_forward(torch.zeros(3, 0), torch.zeros(4, 0), torch.zeros(4))
    assert not kan.inference_fast_path(h)  # gradients recorded: the ops, whose backward exists
    torch.autograd.grad(layer.activate(h).sum() + kan.linear_silu(lin, x).sum(), [layer.act.a, lin.weight])


def test_sample_flow_equal_across_kernels(monkeypatch):
    """The Euler sampler with the C++ kernels (fused neighbour blocks and decoder rows)
    gives the eager reference's flow."""
    torch.manual_seed(0)
    net = _lively(DiFF(TINY.model).eval(), 0.3)
    p1 = torch.randn(2, 40, 3)
    p2 = p1 + 0.02 * torch.randn(2, 40, 3)
    f, s0 = torch.randn(2, 40, 2), 0.01 * torch.randn(2, 40, 3)
    flows = {}
    for backend in ("eager", "cpp"):
        monkeypatch.setenv("MMFLOW_KERNELS", backend)
        with torch.no_grad():
            flows[backend] = sample_flow(net, PairBatch(p1, p2, f, f), s0, 4)
    assert (flows["eager"] - s0).abs().max() > 1e-3  # the field is not trivially zero
    assert torch.allclose(flows["cpp"], flows["eager"], atol=1e-5)


@pytest.mark.parametrize("backend", ["eager", "cpp"])
def test_knn_matches_brute_force(monkeypatch, backend):
    """Both searches (chunked cdist + topk, the C++ kernel) against a float64 sort: the
    same sorted distances, k clipped to M, chunking across the query axis."""

    monkeypatch.setenv("MMFLOW_KERNELS", backend)
    g = torch.Generator().manual_seed(0)
    q, r = torch.randn(2, 70, 3, generator=g), torch.randn(2, 45, 3, generator=g)
    d = torch.cdist(q.double(), r.double())
    for k, chunk in ((7, 32), (45, 4096), (60, 16)):
        idx = knn(q, r, k, chunk=chunk)
        kk = min(k, 45)
        assert idx.shape == (2, 70, kk) and idx.dtype == torch.int64
        assert torch.allclose(d.gather(2, idx), d.sort(dim=-1).values[..., :kk], atol=1e-6)
    twins = torch.zeros(1, 5, 3)  # all equidistant: every index exactly once
    assert sorted(knn(twins, twins, 5)[0, 0].tolist()) == [0, 1, 2, 3, 4]


def test_equal_size_clouds_encode_as_one_batch_exactly():
    """encode() stacks PC1 and PC2 when their shapes match; the features equal those of
    two separate encoder passes (and of the unequal-size path)."""
    torch.manual_seed(0)
    net = DiFF(TINY.model).eval()
    p1, p2 = torch.randn(2, 30, 3), torch.randn(2, 30, 3)
    f1, f2 = torch.randn(2, 30, 2), torch.randn(2, 30, 2)
    with torch.no_grad():
        enc = net.encode(p1, p2, f1, f2)
        centre = p1.mean(dim=1, keepdim=True)
        assert torch.allclose(enc.f1, net.encoder(p1, f1, centre), atol=1e-6)
        assert torch.allclose(enc.f2, net.encoder(p2, f2, centre), atol=1e-6)
        short = net.encode(p1, p2[:, :25], f1, f2[:, :25])
        assert torch.allclose(short.f1, enc.f1, atol=1e-6) and short.f2.shape == (2, 25, TINY.model.width)
        with pytest.raises(ValueError, match="use_features"):
            net.encode(p1, p2, None, None)
