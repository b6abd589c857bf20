"""Behaviour that the module split made explicit: the rectified path and the loss, the
start state, FLOT's transport, the skinning-weight parts, JSON split files and parallel
prepare."""
import json
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch

from diff_model.config import CONFIGS
from diff_model.flot import FLOT
from diff_model.flow_matching import flow_matching_loss, rectified_path, start_state
from mmflow_data.annotate import joint_part, vertex_parts
from mmflow_data.mmbody import MmBodyRoot
from mmflow_data.prepare import PrepareConfig, prepare, read_skin_weights, reference_vertex_parts
from mmflow_data.shards import ShardDataset
from mmflow_data.synth.write import MODEL_FILE

TINY = CONFIGS["tiny"]


def test_rectified_path_ends_and_velocity():
    g = torch.Generator().manual_seed(0)
    s0, gt = torch.randn(2, 5, 3, generator=g), torch.randn(2, 5, 3, generator=g)
    for tv in (0.0, 1.0, 0.3):
        st, target = rectified_path(s0, gt, torch.full((2,), tv))
        assert torch.allclose(st, s0 + tv * (gt - s0)) and torch.allclose(target, gt - s0)


def _batch(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    b = {k: torch.randn(2, n, 3, generator=g) * 0.02 for k in ("pc1", "pc2", "flow", "prior_radial", "prior_doppler")}
    b["pc1"] = b["pc1"] + torch.tensor([0.0, 3.0, 0.0])
    b["pc2"] = b["pc2"] + torch.tensor([0.0, 3.0, 0.0])
    b["feat1"], b["feat2"] = torch.randn(2, n, 2, generator=g), torch.randn(2, n, 2, generator=g)
    b["flow_valid"] = torch.ones(2, n, dtype=torch.bool)
    b["flow_valid"][:, -4:] = False
    return b


def test_loss_is_zero_for_the_true_velocity_and_the_mse_otherwise():
    b = _batch()
    oracle = lambda x1, x2, f1, f2, cond, st, t: (b["flow"] - st) / (1 - t)[:, None, None]  # noqa: E731
    assert float(flow_matching_loss(oracle, b, TINY, torch.Generator().manual_seed(3))) < 1e-10
    zero = lambda x1, x2, f1, f2, cond, st, t: torch.zeros_like(st)  # noqa: E731
    g = torch.Generator().manual_seed(3)
    loss = float(flow_matching_loss(zero, b, TINY, g))
    s0 = start_state(TINY.prior, b["prior_doppler"], b["prior_radial"], TINY, torch.Generator().manual_seed(3),
                     xyz=b["pc1"])
    ok = b["flow_valid"]
    expect = float(((b["flow"] - s0) ** 2).sum(-1)[ok].mean() / 3)  # invalid points do not count
    assert loss == pytest.approx(expect, rel=1e-5)


def test_start_state_priors():
    b = _batch()
    cfg = replace(TINY, alpha=0.5, sigma=0.01, gaussian_std_m=2.0)
    exact = start_state("doppler", b["prior_doppler"], b["prior_radial"], cfg, noise=False)
    assert torch.equal(exact, 0.5 * b["prior_doppler"])
    assert torch.equal(start_state("radial_gt", b["prior_doppler"], b["prior_radial"], cfg, noise=False),
                       0.5 * b["prior_radial"])
    big = {k: torch.zeros(4, 4096, 3) for k in ("d", "r")}
    noisy = start_state("doppler", big["d"], big["r"], cfg, torch.Generator().manual_seed(0))
    assert float(noisy.std()) == pytest.approx(0.01, rel=0.05)
    gauss = start_state("gaussian", big["d"], big["r"], cfg, torch.Generator().manual_seed(0))
    assert float(gauss.std()) == pytest.approx(2.0, rel=0.05)


def test_flot_transport_matches_like_features_and_respects_the_support():
    torch.manual_seed(0)
    net = FLOT(sinkhorn_iters=50)
    with torch.no_grad():
        net.log_epsilon.fill_(-20.0)   # entropy at its floor
        net.log_gamma.fill_(10.0)      # mass penalty large: nearly balanced transport
    n = 12
    f = torch.nn.functional.normalize(torch.randn(1, n, 8), dim=-1)
    xyz1 = torch.rand(1, n, 3) * 0.3
    perm = torch.randperm(n)
    xyz2 = (xyz1 + 0.01)[:, perm]
    T = net.transport(f, f[:, perm], xyz1, xyz2)
    assert T.shape == (1, n, n) and torch.isfinite(T).all()
    # each source point sends its mass to the target with its own feature
    assert torch.equal(T[0].argmax(dim=1), torch.argsort(perm))
    assert torch.allclose(T.sum(dim=2), torch.full((1, n), 1.0 / n), rtol=0.05)
    # no mass to targets beyond the support radius
    far = xyz2 + torch.tensor([5.0, 0.0, 0.0])
    assert float(net.transport(f, f[:, perm], xyz1, far).abs().max()) == 0.0


def test_skinning_weight_parts(synth_root, tmp_path):
    weights = read_skin_weights(str(synth_root / MODEL_FILE))
    seq = MmBodyRoot(synth_root).sequences[0]
    by_weights = reference_vertex_parts(seq, weights)
    assert by_weights.shape == (weights.shape[0],)
    assert np.array_equal(by_weights, joint_part()[np.argmax(weights, axis=1)])
    mesh = seq.mesh(seq.frames[0])
    by_bone = vertex_parts(mesh.vertices, mesh.joints)
    assert 0.6 < np.mean(by_weights == by_bone) < 1.0  # two honest rules, mostly agreeing, not the same
    out = tmp_path / "skin"
    prepare(synth_root, out, PrepareConfig(body_model=str(synth_root / MODEL_FILE)), progress=False)
    plain = tmp_path / "plain"
    prepare(synth_root, plain, PrepareConfig(annotate=replace(PrepareConfig().annotate, solver="kabsch")),
            progress=False)
    ds = ShardDataset(out)
    assert ds.attrs()["config"]["body_model"].endswith("SMPLX_PROCEDURAL.npz")
    assert len(ds) == len(ShardDataset(plain))


def test_json_split_file_picks_and_names_splits(synth_root, tmp_path):
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train/sequence_1": "val", "test/lab1/sequence_0": "heldout"}))
    out = tmp_path / "out"
    s = prepare(synth_root, out, PrepareConfig(split=str(split)), progress=False)
    assert sorted(q["sequence"] for q in s["sequences"]) == ["test/lab1/sequence_0", "train/sequence_1"]
    assert set(ShardDataset(out).samples[i]["split"] for i in range(len(ShardDataset(out)))) == {"val", "heldout"}
    assert (out / "val" / "train" / "sequence_1.h5").is_file()
    assert (out / "heldout" / "test" / "lab1" / "sequence_0.h5").is_file()


def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        attrs = {k: v for k, v in f.attrs.items() if k != "created"}
    return out, attrs


def test_two_workers_write_what_one_writes(synth_root, tmp_path):
    prepare(synth_root, tmp_path / "one", PrepareConfig(), workers=1, progress=False)
    prepare(synth_root, tmp_path / "two", PrepareConfig(), workers=2, progress=False)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*.h5"))
    assert files == sorted(p.relative_to(tmp_path / "two") for p in (tmp_path / "two").rglob("*.h5")) and files
    for rel in files:
        (a, aa), (b, ab) = _datasets(tmp_path / "one" / rel), _datasets(tmp_path / "two" / rel)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
        assert {k: str(v) for k, v in aa.items()} == {k: str(v) for k, v in ab.items()}
    assert json.loads((tmp_path / "one" / "index.json").read_text()) == json.loads(
        (tmp_path / "two" / "index.json").read_text())
