"""mmflow_data.body_model: a --body-model file that is not an SMPL-X model is one line naming it
in every command that takes one, and nothing is written."""

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mmflow_data.cli import main as mm
from tests.conftest import one_line_error


def write_body_model(path: Path, n_vertices: int = 100, **changes) -> Path:
    """A small file with the arrays and shapes of an SMPL-X model (``changes``: arrays to
    replace; None removes one). Not a body anyone could animate: only the checks read it."""
    rng = np.random.default_rng(0)
    weights = rng.random((n_vertices, 55))
    arrays = dict(
        v_template=rng.normal(size=(n_vertices, 3)),
        f=np.array([[0, 1, 2]]),
        weights=weights / weights.sum(axis=1, keepdims=True),
        J_regressor=np.full((55, n_vertices), 1.0 / n_vertices),
        kintree_table=np.zeros((2, 55), np.int64),
        shapedirs=np.zeros((n_vertices, 3, 4)),
        posedirs=np.zeros((n_vertices, 3, 8)),
    )
    arrays.update(changes)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


def _truncated(path: Path) -> Path:
    data = write_body_model(path).read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


BAD_BODY_MODELS = {
    "an index": (lambda p: p.write_text('{"sequences": []}') and p, "no zip header"),
    "a pickled member": (lambda p: write_body_model(p, f=np.array([{"a": 1}], dtype=object)), "pickle"),
    "no weights": (lambda p: write_body_model(p, weights=None), "no 'weights'"),
    "NaN weights": (lambda p: write_body_model(p, weights=np.full((100, 55), np.nan)), "'weights'"),
    "weights of another model": (lambda p: write_body_model(p, weights=np.full((90, 55), 1 / 55)), "'weights'"),
    "a truncated file": (_truncated, "broken .npz"),
}


def _body_model_commands(synth_root, shard_dir, model, out) -> dict[str, list[str]]:
    seq = synth_root / "train" / "sequence_0"
    return {
        "prepare": ["prepare", str(synth_root), str(out / "p"), "--body-model", str(model)],
        "inspect": ["inspect", str(seq), "--frame", "3", "--body-model", str(model), "--plot", str(out / "i.png")],
        "doppler-check": ["doppler-check", str(synth_root), "--body-model", str(model)],
        "synth": ["synth", str(out / "s"), "--sequences", "1", "--frames", "2", "--body-model", str(model)],
    }


@pytest.mark.parametrize("case", sorted(BAD_BODY_MODELS))
def test_a_file_that_is_not_an_smplx_model_is_one_line_everywhere(synth_root, shard_dir, tmp_path, case):
    make, needle = BAD_BODY_MODELS[case]
    model = make(tmp_path / "SMPLX_NEUTRAL.npz")
    for name, args in _body_model_commands(synth_root, shard_dir, model, tmp_path).items():
        one_line_error(CliRunner().invoke(mm, args), model, needle)
        assert not (tmp_path / "p").exists() and not (tmp_path / "s").exists(), name


def test_a_body_model_of_other_meshes_is_refused_before_labelling(synth_root, tmp_path):
    """Well formed, but 100 vertices against the meshes' 10475: labelling by its weights
    would index past them."""
    model = write_body_model(tmp_path / "SMPLX_SMALL.npz")
    r = CliRunner().invoke(mm, ["prepare", str(synth_root), str(tmp_path / "o"), "--body-model", str(model)])
    one_line_error(r, "10475 vertices", "100")
