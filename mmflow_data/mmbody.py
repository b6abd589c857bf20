"""Reader for the raw mmBody dataset exactly as it lies on disk.

Layout (see README): ``root/train/sequence_<i>`` and ``root/test/<scene>/sequence_<j>``,
each holding ``calib.txt``, ``radar/frame_<K>.npy`` (float64 (N, 6)) and
``mesh/frame_<K>.npz`` (pose, pose_hand, shape, vertices, joints). The radar frame is
the world frame: X right, Y depth (boresight), Z up, metres. This module only reads.
"""

from __future__ import annotations

import ast
import io
import os
import re
import stat
import zipfile
import zlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from . import skeleton as sk
from .errors import UserError
from .files import real, without_tail

NUM_VERTICES = 10475
#: The farthest a mesh position may lie from the radar's origin (m): the Arbe radar sees
#: under 300 m, and mmBody's people stand within 10 m; a coordinate beyond is corrupt.
MAX_MESH_COORD_M = 1000.0
#: Why a frame's mesh is not used (the skip reason prepare logs and validate counts).
UNUSABLE_MESH = f"mesh has NaN, inf or a position beyond {MAX_MESH_COORD_M:g} m"
RADAR_COLUMNS = 6
_FRAME_RE = re.compile(r"^frame_(\d+)\.(npy|npz)$")
_SEQ_RE = re.compile(r"^sequence_(\d+)$")


class MmBodyError(UserError):
    """A raw mmBody file or folder is missing or malformed; the message names it."""

    def __init__(self, path: Path | str, what: str):
        self.path = Path(path)
        super().__init__(f"{path}: {what}")


@dataclass(frozen=True)
class RadarFrame:
    """One radar frame: the raw (N, 6) float64 rows, with xyz (N, 3) m, velocity (N,) m/s
    radial, power (N,) dB-like and rgb (N, 3) uint8 (the colour packed in column 3 as
    float32 bits 0x00RRGGBB, decoded on first use)."""

    raw: np.ndarray

    @property
    def xyz(self) -> np.ndarray:
        return self.raw[:, :3]

    @property
    def velocity(self) -> np.ndarray:
        return self.raw[:, 4]

    @property
    def power(self) -> np.ndarray:
        return self.raw[:, 5]

    @cached_property
    def rgb(self) -> np.ndarray:
        return decode_rgb(self.raw[:, 3])

    @cached_property
    def finite_rows(self) -> np.ndarray:
        """Rows (M,) whose xyz, velocity and power are all finite *in float32*, the type
        the shards store them in (a value beyond float32's range, 1e39 say, would be
        stored as inf); the colour column is packed bits and always finite."""
        with np.errstate(over="ignore"):
            stored = self.raw[:, [0, 1, 2, 4, 5]].astype(np.float32)
        return np.flatnonzero(np.isfinite(stored).all(axis=1))

    @property
    def nonfinite_count(self) -> int:
        """Rows with a NaN or inf value (never annotated)."""
        return len(self.raw) - len(self.finite_rows)

    def __len__(self) -> int:
        return len(self.raw)


@dataclass(frozen=True)
class MeshFrame:
    """One SMPL-X fit in the radar frame (float64): transl (3,), root_orient (3,),
    body_pose (21, 3), hand_pose (2, 15, 3) left/right, betas (16,), vertices (10475, 3),
    joints (55, 3)."""

    transl: np.ndarray
    root_orient: np.ndarray
    body_pose: np.ndarray
    hand_pose: np.ndarray
    betas: np.ndarray
    vertices: np.ndarray
    joints: np.ndarray

    @cached_property
    def global_rotations(self) -> np.ndarray:
        """Global joint rotations (55, 3, 3) chained from the pose parameters; computed once
        per frame (each frame serves two pairs)."""

        return sk.global_rotations(sk.full_pose(self.root_orient, self.body_pose, self.hand_pose))

    @property
    def is_usable(self) -> bool:
        """Every value finite, and every position (vertices, joints, translation) within
        ``MAX_MESH_COORD_M`` of the origin: a corrupt 1e300 is finite, but its flow is not
        in float32."""
        positions = (self.vertices, self.joints, self.transl)
        return bool(
            all(np.isfinite(a).all() and (np.abs(a) <= MAX_MESH_COORD_M).all() for a in positions)
            and np.isfinite(self.root_orient).all()
            and np.isfinite(self.body_pose).all()
        )


def decode_rgb(column3: np.ndarray) -> np.ndarray:
    """Unpack the radar's colour column (float32 bits 0x00RRGGBB) to (N, 3) uint8."""
    bits = np.ascontiguousarray(column3, dtype=np.float32).view(np.uint32)
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=-1).astype(np.uint8)


def encode_rgb(rgb: np.ndarray) -> np.ndarray:
    """Pack (N, 3) uint8 colours into float32 bits 0x00RRGGBB, returned as float64."""
    rgb = np.asarray(rgb, dtype=np.uint32)
    bits = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    return bits.astype(np.uint32).view(np.float32).astype(np.float64)


#: The header numpy's own writers produce for a plain C-order array.
_NPY_HEADER = re.compile(r"\{'descr': '([<>|=]?[a-zA-Z]\d*)', 'fortran_order': False, 'shape': \(([\d, ]*)\), *\}")


def parse_npy(data: bytes) -> np.ndarray:
    """The array in the bytes of one .npy file. The plain case (a C-order numeric array,
    as ``np.save`` writes it) is parsed directly, several times faster than ``np.load``,
    which evaluates every header as a Python literal; anything else goes to ``np.load``
    (never with pickles). Raises ValueError on a truncated or malformed file."""
    if data[:6] == b"\x93NUMPY" and len(data) >= 10:
        start = 10 if data[6] == 1 else 12
        hlen = int.from_bytes(data[8:start], "little")
        m = _NPY_HEADER.fullmatch(data[start : start + hlen].decode("latin1").strip())
        if m is not None:
            dtype = np.dtype(m[1])
            shape = tuple(int(x) for x in m[2].split(",") if x.strip())
            count = int(np.prod(shape))
            if len(data) < start + hlen + count * dtype.itemsize:
                raise ValueError(f"truncated: {len(data) - start - hlen} data bytes for shape {shape} {dtype}")
            if not dtype.hasobject:
                return np.frombuffer(bytearray(data), dtype, count=count, offset=start + hlen).reshape(shape)
    return np.load(io.BytesIO(data), allow_pickle=False)


#: The largest radar frame read (bytes): a million returns of 6 float64 columns and the
#: header; the Arbe frames of mmBody hold a few thousand.
MAX_RADAR_FRAME_BYTES = 6 * 8 * 1_000_000 + 4096
#: The largest mesh or truth .npz read (bytes): a mesh frame is about 0.3 MB uncompressed.
MAX_NPZ_BYTES = 64 << 20
#: The largest calib.txt read (bytes): one line of a dict literal.
MAX_CALIB_BYTES = 1 << 20


def check_readable(path: Path, max_bytes: int, what: str) -> None:
    """MmBodyError unless ``path`` is a regular file (not a FIFO, device or socket, which
    could block or never end) of at most ``max_bytes``; FileNotFoundError passes."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise MmBodyError(path, f"cannot read ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise MmBodyError(path, f"{what} is not a regular file (a FIFO, device or socket); skipped")
    if st.st_size > max_bytes:
        raise MmBodyError(
            path, f"{what} is {st.st_size} bytes, more than the {max_bytes} such a file can hold; skipped"
        )


def read_radar(path: Path | str) -> RadarFrame:
    """Read ``radar/frame_K.npy``; raise MmBodyError naming the file on any problem."""
    path = Path(path)
    try:
        check_readable(path, MAX_RADAR_FRAME_BYTES, "radar file")
        arr = parse_npy(path.read_bytes())
    except FileNotFoundError:
        raise MmBodyError(path, "radar file is missing") from None
    except Exception as exc:  # truncated or not an npy at all
        raise MmBodyError(path, f"not a valid .npy radar file ({exc})") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] != RADAR_COLUMNS:
        raise MmBodyError(
            path, f"expected a radar array of shape (N, {RADAR_COLUMNS}), got {getattr(arr, 'shape', None)}"
        )
    if arr.dtype != np.float64:
        raise MmBodyError(path, f"expected dtype float64, got {arr.dtype}")
    return RadarFrame(raw=arr)


_MESH_KEYS = {"pose": (69,), "pose_hand": (90,), "shape": (16,), "vertices": (NUM_VERTICES, 3), "joints": (55, 3)}


def read_npz(path: Path, keys) -> dict[str, np.ndarray]:
    """The arrays ``keys`` of an .npz file, through ``parse_npy``. MmBodyError naming the
    file for a missing key or a file that is not a readable .npz; FileNotFoundError passes
    through, so that callers can say which file is missing."""
    check_readable(path, MAX_NPZ_BYTES, ".npz file")
    try:
        with zipfile.ZipFile(path) as z:
            members = {n[:-4] if n.endswith(".npy") else n: n for n in z.namelist()}
            missing = [k for k in keys if k not in members]
            if missing:
                raise MmBodyError(path, f"file lacks key '{missing[0]}' (has {sorted(members)})")
            return {k: parse_npy(z.read(members[k])) for k in keys}
    except (MmBodyError, FileNotFoundError):
        raise
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError) as exc:
        raise MmBodyError(path, f"not a valid .npz file ({exc})") from None


def read_mesh(path: Path | str) -> MeshFrame:
    """Read ``mesh/frame_K.npz``; raise MmBodyError naming the file and key on any problem."""
    path = Path(path)
    try:
        data = read_npz(path, _MESH_KEYS)
    except FileNotFoundError:
        raise MmBodyError(path, "mesh file is missing") from None
    for key, shape in _MESH_KEYS.items():
        a = data[key]
        if a.shape != shape:
            raise MmBodyError(path, f"key '{key}' has shape {a.shape}, expected {shape}")
        if not np.issubdtype(a.dtype, np.floating):
            raise MmBodyError(path, f"key '{key}' has dtype {a.dtype}, expected float")
        data[key] = a.astype(np.float64, copy=False)
    pose = data["pose"]
    return MeshFrame(
        transl=pose[0:3],
        root_orient=pose[3:6],
        body_pose=pose[6:69].reshape(21, 3),
        hand_pose=data["pose_hand"].reshape(2, 15, 3),
        betas=data["shape"],
        vertices=data["vertices"],
        joints=data["joints"],
    )


def read_calib(path: Path | str) -> dict:
    """Parse the one-line Python dict literal of ``calib.txt`` (never with eval)."""
    path = Path(path)
    try:
        check_readable(path, MAX_CALIB_BYTES, "calib.txt")
        text = path.read_text().strip().splitlines()[0]
        calib = ast.literal_eval(text)
    except FileNotFoundError:
        raise MmBodyError(path, "calib.txt is missing") from None
    except (ValueError, SyntaxError, IndexError) as exc:
        raise MmBodyError(path, f"calib.txt is not a Python dict literal ({exc})") from None
    if not isinstance(calib, dict):
        raise MmBodyError(path, "calib.txt does not hold a dict")
    return calib


@dataclass(frozen=True)
class FrameListing:
    """The frame files of one folder (``radar/`` or ``mesh/``): K -> the file read for
    frame K (``frame_K.ext``, zero-padded names included; where both ``frame_5`` and
    ``frame_005`` exist, the unpadded one), the frames named more than once (K -> their
    names), and K -> the files that are symbolic links out of the sequence folder (never
    read)."""

    files: dict[int, Path]
    duplicates: dict[int, list[str]]
    outside: dict[int, Path]


def list_frames(folder: Path, ext: str) -> FrameListing:
    """The FrameListing of ``folder`` (empty when it does not exist)."""
    files: dict[int, Path] = {}
    names: dict[int, list[str]] = {}
    outside: dict[int, Path] = {}
    if folder.is_dir():
        home = real(folder.parent)
        for p in sorted(folder.iterdir(), key=lambda q: (len(q.name), q.name)):
            m = _FRAME_RE.match(p.name)
            if not (m and m.group(2) == ext):
                continue
            k = int(m.group(1))
            if p.is_symlink() and home not in real(p).parents:
                outside[k] = p
                continue
            files.setdefault(k, p)
            names.setdefault(k, []).append(p.name)
    return FrameListing(files, {k: v for k, v in names.items() if len(v) > 1}, outside)


def is_sequence_folder(path: Path) -> bool:
    """Whether ``path`` (e.g. a shard's recorded source) is a raw sequence folder on this
    machine: an absolute path, not a filesystem root, holding ``radar/``."""
    path = Path(path)
    return path.is_absolute() and path != Path(path.anchor) and (path / "radar").is_dir()


def root_of(source_path: str | Path, seq_id: str, shard: Path | str) -> Path:
    """The mmBody root that holds the sequence ``seq_id`` at ``source_path`` (the
    ``source_path`` and ``sequence`` attributes of the file ``shard``): the path with the
    id's components taken off its end. A path that does not end in the id is an
    :class:`MmBodyError` naming the shard."""
    root = without_tail(source_path, seq_id)
    if root is None:
        raise MmBodyError(shard, f"its raw source {str(source_path)!r} does not end in its sequence '{seq_id}'")
    return root


@dataclass
class Sequence:
    """One recorded sequence. ``seq_id`` is stable: 'train/sequence_3', 'test/lab1/sequence_0'."""

    seq_id: str
    path: Path
    _valid_cache: dict[int, bool] = field(default_factory=dict, repr=False)

    @property
    def split(self) -> str:
        return self.seq_id.split("/")[0]

    @cached_property
    def _listings(self) -> dict[str, FrameListing]:
        """The frame files of ``radar/`` and ``mesh/``, each folder listed once."""
        return {"radar": list_frames(self.path / "radar", "npy"), "mesh": list_frames(self.path / "mesh", "npz")}

    @property
    def _radar_files(self) -> dict[int, Path]:
        return self._listings["radar"].files

    @property
    def _mesh_files(self) -> dict[int, Path]:
        return self._listings["mesh"].files

    @cached_property
    def duplicate_frames(self) -> dict[int, list[str]]:
        """Frames named more than once (``frame_1`` and ``frame_01``): K -> the files."""
        dup: dict[int, list[str]] = {}
        for sub, listing in self._listings.items():
            for k, names in listing.duplicates.items():
                dup.setdefault(k, []).extend(f"{sub}/{n}" for n in names)
        return dict(sorted(dup.items()))

    @property
    def outside_links(self) -> dict[int, Path]:
        """K -> frame files that are symbolic links out of the sequence folder (skipped)."""
        return {k: p for listing in self._listings.values() for k, p in listing.outside.items()}

    @cached_property
    def frames(self) -> list[int]:
        """Frame indices K present in both radar/ and mesh/, sorted numerically."""
        return sorted(set(self._radar_files) & set(self._mesh_files))

    @cached_property
    def unmatched_frames(self) -> list[int]:
        """Frames with only one of radar/mesh on disk."""
        return sorted(set(self._radar_files) ^ set(self._mesh_files))

    @property
    def gaps(self) -> list[tuple[int, int]]:
        """Missing runs (first, last) of K between the first and the last frame."""
        out, f = [], self.frames
        for a, b in zip(f[:-1], f[1:]):
            if b > a + 1:
                out.append((a + 1, b - 1))
        return out

    def radar_path(self, k: int) -> Path:
        """The radar file listed for frame K (its name as on disk)."""
        return self._radar_files.get(k, self.path / "radar" / f"frame_{k}.npy")

    def mesh_path(self, k: int) -> Path:
        return self._mesh_files.get(k, self.path / "mesh" / f"frame_{k}.npz")

    def truth_path(self, k: int) -> Path:
        """Synthetic-only truth sidecar; real mmBody has none."""
        return self.path / "truth" / f"frame_{k}.npz"

    def radar(self, k: int) -> RadarFrame:
        return read_radar(self.radar_path(k))

    def mesh(self, k: int) -> MeshFrame:
        return read_mesh(self.mesh_path(k))

    def calib(self) -> dict:
        return read_calib(self.path / "calib.txt")

    def is_valid(self, k: int) -> bool:
        """True when the mesh of frame K reads and is usable (``Mesh.is_usable``; cached)."""
        if k not in self._valid_cache:
            try:
                self._valid_cache[k] = self.mesh(k).is_usable
            except MmBodyError:
                self._valid_cache[k] = False
        return self._valid_cache[k]

    def invalid_frames(self) -> list[int]:
        return [k for k in self.frames if not self.is_valid(k)]

    def pairs(self) -> list[tuple[int, int]]:
        """Valid pairs (K, K+1): both frames present and both meshes usable."""
        present = set(self.frames)
        return [(k, k + 1) for k in self.frames if k + 1 in present and self.is_valid(k) and self.is_valid(k + 1)]


class MmBodyRoot:
    """A raw mmBody root holding ``train/sequence_i`` and ``test/<scene>/sequence_j``."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        if not self.root.is_dir():
            raise MmBodyError(self.root, "mmBody root folder does not exist")
        train, test = self.root / "train", self.root / "test"
        if not train.is_dir() and not test.is_dir():
            raise MmBodyError(self.root, "not an mmBody root: it has neither a 'train/' nor a 'test/' folder")
        seqs: list[Sequence] = []
        for p in self._seq_dirs(train):
            seqs.append(Sequence(f"train/{p.name}", p))
        if test.is_dir():
            for scene in sorted(d for d in test.iterdir() if d.is_dir()):
                for p in self._seq_dirs(scene):
                    seqs.append(Sequence(f"test/{scene.name}/{p.name}", p))
        if not seqs:
            raise MmBodyError(self.root, "not an mmBody root: no 'sequence_<i>' folders under train/ or test/<scene>/")
        self.sequences = seqs

    @staticmethod
    def _seq_dirs(folder: Path) -> list[Path]:
        if not folder.is_dir():
            return []
        dirs = [d for d in folder.iterdir() if d.is_dir() and _SEQ_RE.match(d.name)]
        return sorted(dirs, key=lambda d: int(_SEQ_RE.match(d.name).group(1)))

    def __iter__(self):
        return iter(self.sequences)

    def __len__(self) -> int:
        return len(self.sequences)

    def sequence(self, seq_id: str) -> Sequence:
        for s in self.sequences:
            if s.seq_id == seq_id:
                return s
        raise MmBodyError(self.root, f"no sequence '{seq_id}'")


def validate_sequence(seq: Sequence) -> dict:
    """Counts for one sequence: frames, gaps, invalid frames, pairs (exactly those
    ``prepare`` annotates: both frames' meshes finite and radar files readable), radar
    points per frame, duplicate frame names and links out of the sequence folder."""
    counts, errors, nonfinite, unreadable = [], [], {}, set()
    errors += [f"{p}: a symbolic link out of the sequence folder; skipped" for p in seq.outside_links.values()]
    for k in seq.frames:
        try:
            frame = seq.radar(k)
        except MmBodyError as exc:
            errors.append(str(exc))
            unreadable.add(k)
            continue
        counts.append(len(frame))
        if frame.nonfinite_count:
            nonfinite[str(k)] = frame.nonfinite_count
    invalid = seq.invalid_frames()
    pts = np.array(counts) if counts else np.zeros(0)
    return {
        "sequence": seq.seq_id,
        "frames": len(seq.frames),
        "gaps": [list(g) for g in seq.gaps],
        "unmatched_frames": seq.unmatched_frames,
        "invalid_frames": invalid,
        "nonfinite_rows": nonfinite,
        "pairs": sum(1 for a, b in seq.pairs() if a not in unreadable and b not in unreadable),
        "duplicate_frames": {str(k): v for k, v in seq.duplicate_frames.items()},
        "radar_points": {
            "min": int(pts.min()) if len(pts) else 0,
            "median": float(np.median(pts)) if len(pts) else 0.0,
            "max": int(pts.max()) if len(pts) else 0,
        },
        "errors": errors,
    }
