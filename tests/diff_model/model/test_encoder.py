"""``diff_model.model.encoder``: the geometry inputs of the shared encoder."""

import numpy as np
import pytest
import torch

from diff_model.data.pairs import random_radar_symmetry
from diff_model.model.encoder import geometry_input


@pytest.mark.parametrize("geometry", ["absolute", "centred_rhat"])
def test_geometry_inputs_commute_with_the_radar_symmetry(geometry):

    rng = np.random.default_rng(0)
    xyz = torch.tensor(rng.normal(size=(1, 20, 3)) * 0.3 + [0, 3.5, 0])
    for _ in range(5):
        R = torch.tensor(random_radar_symmetry(rng))
        moved = xyz @ R.T
        a = geometry_input(moved, moved - moved.mean(1, keepdim=True), geometry)
        b = geometry_input(xyz, xyz - xyz.mean(1, keepdim=True), geometry)
        # every 3-column block of the input turns with the points (r_hat included)
        assert torch.allclose(a, torch.cat([blk @ R.T for blk in b.split(3, dim=-1)], dim=-1), atol=1e-9)
