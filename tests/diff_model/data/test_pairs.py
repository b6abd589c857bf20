"""diff_model.data.pairs: training samples at a fixed size, their augmentation."""

import torch

from diff_model.data.pairs import FixedSizePairs, open_split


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


def test_augmented_samples_keep_the_prior_on_the_line_of_sight(shard_dir):

    data = FixedSizePairs(open_split(shard_dir, "train"), 64, 0, augment=True)
    for i in range(4):
        s = data[i]
        r = s["pc1"] / s["pc1"].norm(dim=-1, keepdim=True)
        for key in ("prior_doppler", "prior_radial"):
            cross = torch.linalg.cross(s[key], r)
            assert cross.norm(dim=-1).max() < 1e-5  # still radial after the turn and mirror
