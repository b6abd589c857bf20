"""The one definition of the HDF5 shard schema: every dataset (its dtype, trailing shape,
unit and meaning), the file attributes, the frames table and the schema version.

Layout: ``OUT/<split>/<sequence-id>.h5`` (e.g. ``OUT/train/train/sequence_3.h5``), one file
per sequence. The per-point rows of all its frames are concatenated, one dataset per field
(``/points`` (R, 3), ``/flow`` (R, 3), ...), and the per-part fields stacked per frame
(``/part_transforms`` (F, P, 4, 4), ...). The group ``/frames`` holds, per stored frame in
ascending K: ``k`` (F,), ``offset`` (F + 1,) (frame f owns rows offset[f]:offset[f+1]),
``empty`` and ``has_flow`` (F,), optionally ``name`` (F,), and ``present/<field>`` (F,):
whether frame f has that field (rows of frames without it are zero-filled). The pair
(K, K+1) reads frame K and frame K+1. Few, large datasets keep writing and reading fast.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields

import numpy as np

from ..errors import UserError

SCHEMA_VERSION = 4
#: Versions the reader reads: 3 is 4 without label_margin_m and gt_error_bound_m (absent
#: from its samples, as any field a frame does not have).
READABLE_SCHEMA_VERSIONS = (3, 4)
#: The radar frame, written on every dataset that holds positions or vectors.
RADAR_FRAME = "radar frame: X right, Y depth (boresight), Z up; radar at the origin"
#: How the rows of a shard are laid out, written on the root as its ``layout`` attribute.
LAYOUT = (
    "One file per sequence. Per-point datasets concatenate the rows of all stored frames; frame f (in "
    "ascending K, frames/k[f]) owns rows frames/offset[f]:frames/offset[f+1]. Per-part datasets "
    "(part_transforms, part_valid, part_residual_mm) have one row per frame. frames/present/<field>[f] "
    "says whether frame f has <field>; its rows are zero-filled where it does not. Pair fields of frame K "
    "(flow, flow_valid, prior_radial, ...) describe the pair K -> K+1, present where frames/has_flow[f]."
)
#: The frame rate (Hz) of an imported milliFlow clip, whose release files do not store one:
#: the rate OpenSceneFlow's timestamps for such clips have always been made at. Written on
#: every imported clip; a clip imported before it was written reads it back from here.
MILLIFLOW_FPS_HZ = 10.0
#: Attributes whose value is a list of names: written as HDF5 string arrays.
NAME_LIST_ATTRS = ("part_names", "coarse_names", "label_names")


@dataclass(frozen=True)
class Field:
    """One dataset of the schema: dtype, trailing shape after the row axis, units, what
    it holds, and whether it is expressed in the radar frame."""

    dtype: str
    shape: tuple[int, ...]
    units: str
    description: str
    in_radar_frame: bool = False

    def attrs(self) -> dict:
        """The HDF5 attributes written on the dataset."""
        out = {"units": self.units, "description": self.description}
        if self.in_radar_frame:
            out["frame"] = RADAR_FRAME
        return out


#: Per-point datasets of every frame (N rows: the points of frame K's own crop).
FRAME_FIELDS: dict[str, Field] = {
    "points": Field("float32", (3,), "m", "cropped return positions x, y, z", True),
    "velocity": Field("float32", (), "m/s", "radial velocity as recorded (raw column 4)"),
    "power": Field("float32", (), "dB", "power as recorded (raw column 5); intensity for milliFlow"),
    "raw_index": Field("uint32", (), "1", "row of the point in the raw radar frame file"),
    "part": Field(
        "uint8",
        (),
        "1",
        "body part by the root attribute label_rule (surface: the body surface the return's cell saw; "
        "bone: the nearest bone), an index into the root attribute part_names",
    ),
    "part_coarse": Field("uint8", (), "1", "coarse class, an index into the root attribute coarse_names"),
    "prior_doppler": Field(
        "float32", (3,), "m per frame", "measured Doppler prior alpha*sigma*v/C along the line of sight", True
    ),
    "label_margin_m": Field(
        "float32",
        (),
        "m",
        "distance to the nearest bone of another part minus the distance to "
        "the nearest bone of the label's part: small where the label may be the other part's "
        "(mmflow_data.confidence.label_margin)",
    ),
}
#: Datasets present only where frame K+1 exists (the pair K -> K+1).
PAIR_FIELDS: dict[str, Field] = {
    "flow": Field(
        "float32",
        (3,),
        "m per frame",
        "ground-truth flow K -> K+1 by the root attribute flow_rule (rigid: s = T_part p - p; surface: "
        "the motion of the body surface the return's cell saw)",
        True,
    ),
    "flow_valid": Field("bool", (), "1", "False where the point's part transform is invalid (flow is zero there)"),
    "prior_radial": Field(
        "float32",
        (3,),
        "m per frame",
        "radial projection of the ground-truth flow (derived "
        "from the ground truth: a training prior, an oracle at test time)",
        True,
    ),
}
#: Optional per-point pair datasets.
OPTIONAL_PAIR_FIELDS: dict[str, Field] = {
    "flow_mesh": Field("float32", (3,), "m per frame", "non-rigid flow from the nearest mesh vertices", True),
    "flow_true": Field(
        "float32",
        (3,),
        "m per frame",
        "synthetic data only: the true displacement of the surface point each return came from",
        True,
    ),
    "gt_error_bound_m": Field(
        "float32",
        (),
        "m per frame",
        "bound on the annotation error of the flow at this return: for the rigid rule offset + skin + "
        "label terms (mmflow_data.confidence), for the surface rule a floor plus a multiple of the "
        "spread of the surface motions its cell saw (mmflow_data.surface); 0 where flow_valid is False; "
        "written for the rigid and surface flow rules",
    ),
}
#: Per-part datasets of a pair.
PART_FIELDS: dict[str, Field] = {
    "part_transforms": Field(
        "float64",
        (4, 4),
        "m (translation)",
        "per-part SE(3) K -> K+1 as 4x4 matrices, rows in part_names order; NaN where invalid",
        True,
    ),
    "part_valid": Field("bool", (), "1", "the part's transform is valid"),
    "part_residual_mm": Field(
        "float32",
        (),
        "mm",
        "RMS of the part transform applied to the part's own mesh vertices against their positions at K+1",
    ),
}

ALL_FIELDS: dict[str, Field] = {**FRAME_FIELDS, **PAIR_FIELDS, **OPTIONAL_PAIR_FIELDS, **PART_FIELDS}
#: The datasets of the frames/ group.
FRAME_TABLE: dict[str, Field] = {
    "k": Field("int64", (), "frame", "K of each stored frame, ascending"),
    "offset": Field("int64", (), "row", "frame f owns per-point rows offset[f]:offset[f+1] (F + 1 entries)"),
    "empty": Field("bool", (), "1", "the frame's crop holds no point"),
    "has_flow": Field("bool", (), "1", "the pair K -> K+1 was annotated (pair fields present)"),
    "name": Field("str", (), "", "the source sample's name (milliFlow)"),
}


def point_features(frame: dict) -> np.ndarray:
    """(N, 2) [velocity m/s (0 where the source has none), power or intensity] of a frame."""
    power = frame["power"]
    vel = frame["velocity"] if "velocity" in frame else np.zeros_like(power)
    return np.stack([vel, power], axis=-1).astype(np.float32)


class ShardError(UserError):
    """A shard or shard folder is missing, incomplete or of an unknown schema version."""


@dataclass(frozen=True)
class ShardAttrs:
    """A shard's file attributes: their one definition. ``write_sequence_shard`` writes
    them and ``read_attrs`` reads them back; a key an older shard lacks takes the
    default named here, and a key this version does not know is passed over.

    sequence, split: the sequence's id ('train/sequence_0') and split.
    source_path: the raw sequence folder (mmBody) or clip folder (milliFlow) read.
    source_format: 'mmbody' (annotated from raw frames here) or 'milliflow' (imported).
    fps: frames per second (Hz) of the sequence: prepare's C, or the source's own rate
        (MILLIFLOW_FPS_HZ for an imported milliFlow clip that does not store one).
    created, package_version: when and by which version of this package.
    has_doppler: whether the points carry a measured Doppler velocity.
    power_is: what the ``power`` field holds ('power' in dB, or milliFlow's 'intensity').
    part_names, coarse_names, label_names: the names of ``part``, ``part_coarse`` and,
        for imported sources, the source's own classes; skeleton_parents (55,): each
        SMPL-X joint's parent (-1 at the root), mmBody only.
    prior_radial_source, prior_doppler_source: where the two radial priors come from.
    config: the PrepareConfig the shard was made with (mmBody; ``None`` when imported),
        and its main settings repeated as fields for readers that do not parse it:
        radius_m (m), crop_to, fps (Hz), doppler_scale, doppler_sign, solver, flow_rule,
        label_rule (absent from shards made before label rules existed: 'bone').
    skipped_frames, skipped_pairs, truth_unreadable: frame K (as text) -> why it was
        left out; nonfinite_rows_dropped: frame K -> radar rows dropped as NaN or inf.
    pair_layout: how samples map to frames when that is not (K, K + 1) (milliFlow).
    layout, schema_version, complete: written by the writer itself (``LAYOUT``,
        ``SCHEMA_VERSION``, and True once every dataset is in place)."""

    sequence: str
    split: str
    source_path: str = ""
    source_format: str = "mmbody"  # the only source before milliFlow's import existed
    created: str = ""
    package_version: str = ""
    has_doppler: bool = True
    power_is: str = "power"
    part_names: tuple[str, ...] = ()
    coarse_names: tuple[str, ...] = ()
    label_names: tuple[str, ...] = ()
    skeleton_parents: tuple[int, ...] = ()
    prior_radial_source: str = ""
    prior_doppler_source: str = ""
    config: dict | None = None
    radius_m: float | None = None
    crop_to: str | None = None
    fps: float | None = None
    doppler_scale: float | None = None
    doppler_sign: float | None = None
    solver: str | None = None
    flow_rule: str | None = None
    label_rule: str | None = None
    skipped_frames: dict = field(default_factory=dict)
    skipped_pairs: dict = field(default_factory=dict)
    truth_unreadable: dict = field(default_factory=dict)
    nonfinite_rows_dropped: dict = field(default_factory=dict)
    pair_layout: str = ""
    layout: str = LAYOUT
    schema_version: int = SCHEMA_VERSION
    complete: bool = False

    @classmethod
    def from_file(cls, values: dict, path) -> ShardAttrs:
        """The attributes as read from ``path`` (decoded): ShardError naming the file when
        a required one is missing."""
        known = {f.name for f in fields(cls)}
        kept = {k: v for k, v in values.items() if k in known}
        missing = [
            f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING and f.name not in kept
        ]
        if missing:
            raise ShardError(f"{path}: not a shard of this project (no file attribute {', '.join(missing)})")
        for k in NAME_LIST_ATTRS + ("skeleton_parents",):
            if k in kept:
                kept[k] = tuple(kept[k])
        if kept.get("source_format") == "milliflow":
            kept.setdefault("fps", MILLIFLOW_FPS_HZ)
        return cls(**kept)


FRAMES_GROUP = "frames"


def version_fault(version, kind: str, readable: tuple[int, ...], redo: str = "re-run 'mmflow prepare'") -> str | None:
    """What is wrong with a file's stored schema ``version`` for this package, which reads
    the versions ``readable``, or None: not a number (a damaged file), newer than this
    package (upgrade it: ``redo`` would write an older one), or older than it reads."""
    if isinstance(version, np.generic):
        version = version.item()
    if not isinstance(version, int) or isinstance(version, bool):
        shown = version.decode(errors="replace") if isinstance(version, bytes) else version
        return f"damaged file: its schema_version {shown!r} is not a number"
    reads = ", ".join(map(str, readable))
    if version > max(readable):
        return f"{kind} schema version {version} was written by a newer mmflow (this one reads {reads}); upgrade mmflow"
    if version not in readable:
        return f"{kind} schema version {version} is not supported (this one reads {reads}); {redo}"
    return None
