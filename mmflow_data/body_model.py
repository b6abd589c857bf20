"""An SMPL-X model file (``SMPLX_*.npz``), checked before anything uses it.

Every command that takes ``--body-model`` reads the file here: as a regular file within
a size bound (a FIFO or ``/dev/zero`` is refused, never read), as an ``.npz`` archive
without pickled members, and with the arrays SMPL-X needs in the shapes it needs. A file
that is not an SMPL-X model is one line naming the file and the fault.

The ``smplx`` package itself loads ``.npz`` models with ``allow_pickle=True``, so
:func:`checked_copy` gives it a private copy of bytes already checked here: what it loads
can hold no pickle, whatever happens to the user's file meanwhile.
"""

from __future__ import annotations

import functools
import io
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .errors import UserError, describe_os_error
from .files import read_bounded

#: The largest body model file read (bytes). The official SMPL-X files are 100-170 MB.
MAX_BODY_MODEL_BYTES = 1 << 30
#: SMPL-X's joints: body, jaw, eyes and both hands.
SMPLX_JOINTS = 55
#: The arrays the smplx package reads from a model, with the shape each must have
#: (V: vertices, F: faces, J: joints; None: any length).
REQUIRED_SHAPES = {
    "v_template": ("V", 3),
    "f": ("F", 3),
    "weights": ("V", "J"),
    "J_regressor": ("J", "V"),
    "kintree_table": (2, "J"),
    "shapedirs": ("V", 3, None),
    "posedirs": ("V", 3, None),
}


#: The first bytes of a zip archive, which an ``.npz`` file is.
ZIP_MAGIC = b"PK\x03\x04"


class BodyModelError(UserError):
    """A ``--body-model`` file that is not an SMPL-X model; the message names it."""


def read_smplx_arrays(path: Path | str) -> dict[str, np.ndarray]:
    """Every array of the SMPL-X model file ``path``, checked (see the module); raises
    :class:`BodyModelError` naming the file and the fault."""
    return _checked(path, _load_npz(path, read_bounded(path, MAX_BODY_MODEL_BYTES, "body model file")))


def _checked(path, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``arrays`` when they hold what SMPL-X needs in its shapes, finite skinning weights
    that sum to 1 and faces of the model's vertices; else :class:`BodyModelError`."""
    sizes = {"J": SMPLX_JOINTS}
    for key, shape in REQUIRED_SHAPES.items():
        if key not in arrays:
            raise BodyModelError(f"{path}: not an SMPL-X model: it holds no '{key}' array")
        got = arrays[key].shape
        fits = len(got) == len(shape)
        for n, want in zip(got, shape) if fits else ():
            want = sizes.setdefault(want, n) if isinstance(want, str) else want
            fits = fits and (want is None or n == want)
        if not fits:
            raise BodyModelError(f"{path}: not an SMPL-X model: '{key}' has shape {got}, not {_spell(shape, sizes)}")
    for key in ("v_template", "weights", "J_regressor", "shapedirs", "posedirs"):
        if arrays[key].dtype.kind != "f" or not np.all(np.isfinite(arrays[key])):
            raise BodyModelError(f"{path}: '{key}' is not finite floating point")
    if np.any(arrays["weights"] < 0) or not np.allclose(arrays["weights"].sum(axis=1), 1.0, atol=1e-3):
        raise BodyModelError(f"{path}: 'weights' are not skinning weights (each vertex's must be >= 0 and sum to 1)")
    faces = arrays["f"]
    if faces.dtype.kind not in "iu" or faces.size and (faces.min() < 0 or faces.max() >= sizes["V"]):
        raise BodyModelError(f"{path}: 'f' is not a face list of the model's {sizes['V']} vertices")
    return arrays


def read_skin_weights(path: Path | str | None) -> np.ndarray | None:
    """The skinning weights (V, 55) of an SMPL-X model file, or None without one. Read
    once per version of the file (prepare asks for them once per sequence)."""
    return None if path is None else _cached_arrays(path)[0]


def read_body_faces(path: Path | str) -> np.ndarray:
    """The triangles (F, 3) int64 of an SMPL-X model file (the surface rule casts rays at
    them), read once per version of the file."""
    return _cached_arrays(path)[1]


def _cached_arrays(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    try:
        st = os.stat(path)
    except OSError as exc:
        raise BodyModelError(describe_os_error(exc, path)) from None
    return _weights_and_faces(os.path.realpath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=2)
def _weights_and_faces(path: str, *version) -> tuple[np.ndarray, np.ndarray]:
    arrays = read_smplx_arrays(path)
    weights, faces = arrays["weights"], arrays["f"].astype(np.int64)
    for a in (weights, faces):
        a.setflags(write=False)  # shared by every caller of the cache
    return weights, faces


def checked_copy(path: Path | str, folder: Path | str) -> Path:
    """A copy of the model file ``path`` in ``folder``, named as smplx requires
    (``SMPLX_*.npz``), written from the very bytes that were checked."""
    data = read_bounded(path, MAX_BODY_MODEL_BYTES, "body model file")
    _checked(path, _load_npz(path, data))
    copy = Path(folder) / "SMPLX_CHECKED.npz"
    copy.write_bytes(data)
    return copy


def load_checked_smplx(path: Path | str, load):
    """``load(copy)`` on a private, checked copy of ``path`` (see :func:`checked_copy`)."""
    with tempfile.TemporaryDirectory(prefix="mmflow-body-") as folder:
        return load(checked_copy(path, folder))


def _load_npz(path, data: bytes) -> dict[str, np.ndarray]:
    """The members of the ``.npz`` archive ``data``, none of them a pickle."""
    if not data.startswith(ZIP_MAGIC):
        raise BodyModelError(f"{path}: not an SMPL-X model: not an .npz archive (no zip header)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except ValueError:  # numpy's answer to a pickled member when pickles are not allowed
        raise BodyModelError(f"{path}: not an SMPL-X model: a member is a pickle, which is never loaded") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise BodyModelError(f"{path}: not an SMPL-X model: a broken .npz archive ({exc})") from None


def _spell(shape, sizes: dict) -> str:
    return "(" + ", ".join("any" if d is None else str(sizes.get(d, d)) for d in shape) + ")"
