"""Import of the milliFlow release into the project's shard schema.

milliFlow samples are JSON files ``root/{train,val,test}/<person>/<clip>/*.json``, in the
order of the last number in the file name, as milliFlow's own loader sorts them
(``sample_12.json``, ``a-12.json`` and a bare ``12.json`` are all sample 12; a name with
no number is skipped and counted). Each holds ``pc1`` (N x >= 5: x, y, z, intensity,
body-part label 0-4 named by ``LABEL_NAMES``, and in training files a mask column whose
zero marks the points used by the loss), ``pc2`` (M x >= 4: x, y, z, intensity) and
``gt``, the target *positions* p + s (N x 3): flow = gt - pc1[:, :3].

A Vayyar radar has no Doppler: the shards hold intensity in place of power, no velocity
and no measured prior; ``prior_radial`` is derived from the ground truth and the file
attributes say so. Each JSON sample becomes the pair of frames (2j, 2j + 1): its pc1 with
flow, then its pc2, so no assumption is made that consecutive samples share frames.
"""

from __future__ import annotations

import json
import re
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import __version__
from .doppler import radial_prior
from .errors import UserError
from .files import InputError, OutputFolder, atomic_write, plan_outputs, read_bounded, real
from .shards import MILLIFLOW_FPS_HZ, ShardAttrs, mark_unfinished, redo_reason, write_index, write_sequence_shard

SPLITS = ("train", "val", "test")
#: milliFlow's own names of its body-part labels 0..4.
LABEL_NAMES = ("r_arm", "l_arm", "r_leg", "l_leg", "body")
_LAST_NUMBER = re.compile(r"(\d+)\D*$")


class MilliFlowError(UserError):
    """A malformed milliFlow file; the message names the file and the field."""


def sample_index(path: Path) -> int | None:
    """The sample number of a file: the last number in its name (None when it has none)."""
    m = _LAST_NUMBER.search(Path(path).stem)
    return int(m.group(1)) if m else None


def _array(path: Path, data: dict, key: str, min_cols: int) -> np.ndarray:
    if key not in data:
        raise MilliFlowError(f"{path}: field '{key}' is missing")
    try:
        a = np.asarray(data[key], dtype=np.float64)
    except (ValueError, TypeError):
        raise MilliFlowError(f"{path}: field '{key}' is not a numeric table") from None
    if a.ndim != 2 or a.shape[1] < min_cols:
        raise MilliFlowError(f"{path}: field '{key}' has shape {a.shape}, expected (N, >= {min_cols})")
    with np.errstate(over="ignore"):
        stored = a.astype(np.float32)  # the shards' type: 1e39 is finite here but inf there
    if not np.isfinite(stored).all():
        raise MilliFlowError(f"{path}: field '{key}' holds NaN or inf, or values beyond float32's range")
    return a


#: The largest milliFlow sample read (bytes): a sample is two clouds of a few hundred
#: points as JSON text (tens of kB). Measured (``/usr/bin/time``): an import that holds
#: one 30 MB sample peaks at 208 MB resident, against 87 MB without it; a 140 MB sample
#: is skipped and counted, never parsed (parsing it would peak at 2.1 GB).
MAX_SAMPLE_BYTES = 32 << 20


def read_sample(path: Path) -> dict:
    """One milliFlow JSON sample as arrays; MilliFlowError naming file and field otherwise."""
    path = Path(path)
    try:
        data = json.loads(read_bounded(path, MAX_SAMPLE_BYTES, "milliFlow sample").decode("utf-8"))
    except InputError as exc:
        raise MilliFlowError(str(exc)) from None
    except UnicodeDecodeError as exc:
        raise MilliFlowError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise MilliFlowError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise MilliFlowError(f"{path}: JSON nested too deeply to be a milliFlow sample") from None
    except OSError as exc:
        raise MilliFlowError(f"{path}: cannot read ({exc})") from None
    if not isinstance(data, dict):
        raise MilliFlowError(f"{path}: expected a JSON object with pc1, pc2 and gt")
    pc1 = _array(path, data, "pc1", 5)
    pc2 = _array(path, data, "pc2", 4)
    gt = _array(path, data, "gt", 3)
    if len(gt) != len(pc1):
        raise MilliFlowError(f"{path}: field 'gt' has {len(gt)} rows but 'pc1' has {len(pc1)}")
    labels = pc1[:, 4]
    if np.any((labels < 0) | (labels >= len(LABEL_NAMES)) | (labels != np.round(labels))):
        raise MilliFlowError(
            f"{path}: field 'pc1' column 4 (body-part label) must hold integers "
            f"0..{len(LABEL_NAMES) - 1} ({', '.join(LABEL_NAMES)})"
        )
    valid = pc1[:, 5] == 0 if pc1.shape[1] >= 6 else np.ones(len(pc1), bool)
    return {
        "pc1": pc1[:, :3],
        "intensity1": pc1[:, 3],
        "label": labels.astype(np.uint8),
        "valid": valid,
        "pc2": pc2[:, :3],
        "intensity2": pc2[:, 3],
        "flow": gt[:, :3] - pc1[:, :3],
    }


def list_clips(root: Path) -> list[tuple[str, str, list[Path]]]:
    """(split, clip id 'person/clip', sample files in sample order, files skipped for
    having no number) for every clip of the release."""
    root = Path(root)
    if not root.is_dir():
        raise MilliFlowError(f"{root}: milliFlow root folder does not exist")
    out = []
    for split in SPLITS:
        for clip in sorted(p for p in (root / split).glob("*/*") if p.is_dir()):
            listed = list(clip.glob("*.json"))
            files = sorted((f for f in listed if sample_index(f) is not None), key=lambda f: (sample_index(f), f.name))
            unnumbered = sorted(f for f in listed if sample_index(f) is None)
            if files or unnumbered:
                out.append((split, f"{clip.parent.name}/{clip.name}", files, unnumbered))
    if not out:
        raise MilliFlowError(f"{root}: no clips found under {'/'.join(SPLITS)}/<person>/<clip>/*.json")
    return out


def import_clip(split: str, clip: str, files: list[Path], out_path: Path, unnumbered=()) -> dict:
    """Write one clip's shard atomically; malformed samples are skipped and counted."""
    records = {}
    skipped = {f.name: f"{f}: file name holds no sample number" for f in unnumbered}
    if not files:  # nothing to import: the summary says why, no shard
        return {"sequence": clip, "split": split, "samples": 0, "skipped": skipped}
    for j, path in enumerate(files):
        try:
            s = read_sample(path)
        except MilliFlowError as exc:
            skipped[path.name] = str(exc)
            continue
        # the prior from the stored float32 values, so that re-importing an export reproduces it
        points, flow = s["pc1"].astype(np.float32), s["flow"].astype(np.float32)
        records[2 * j] = {
            "points": s["pc1"],
            "power": s["intensity1"],
            "part_coarse": s["label"],
            "flow": s["flow"],
            "flow_valid": s["valid"],
            "name": path.stem,
            "prior_radial": radial_prior(flow.astype(np.float64), points.astype(np.float64)),
            "empty": len(s["pc1"]) == 0,
        }
        records[2 * j + 1] = {
            "points": s["pc2"],
            "power": s["intensity2"],
            "part_coarse": np.zeros(len(s["pc2"]), np.uint8),
            "name": path.stem + ":pc2",
            "empty": len(s["pc2"]) == 0,
        }
    attrs = ShardAttrs(
        **{
            "source_path": str(files[0].parent),
            "sequence": clip,
            "split": split,
            "source_format": "milliflow",
            "has_doppler": False,
            "power_is": "intensity",
            "prior_radial_source": "ground-truth flow: an oracle when used at test time",
            "coarse_names": list(LABEL_NAMES),
            "label_names": list(LABEL_NAMES),
            "part_names": [],
            "skipped_frames": skipped,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "package_version": __version__,
            "pair_layout": "sample j = frames (2j, 2j+1): pc1 with flow, then pc2",
            "fps": MILLIFLOW_FPS_HZ,
        }
    )
    summary = {"sequence": clip, "split": split, "samples": len(records) // 2, "skipped": skipped}
    if records:
        write_sequence_shard(out_path, records, attrs)
    return summary


def import_milliflow(root: Path | str, out_dir: Path | str, progress: bool = True) -> dict:
    """Import every clip (resumable: complete shards are kept), then rebuild the index."""

    root = real(root)
    clips = list_clips(root)
    clip_folders = {f.parent for _, _, files, unnumbered in clips for f in [*files, *unnumbered]}  # linked ones too
    with OutputFolder(out_dir, source=[root, *sorted(clip_folders)], command="mmflow import-milliflow") as out:
        t0 = time.perf_counter()
        todo, done = plan_outputs(out, clips, lambda c: (c[0], f"{c[1]}.h5"), redo_reason)
        mark_unfinished(out.out_dir, "mmflow import-milliflow")
        summaries = [
            import_clip(split, clip, files, path, unnumbered)
            for (split, clip, files, unnumbered), path, _ in tqdm(
                todo, desc="import", unit="clip", disable=not progress
            )
        ]
        paths = [path for _, path, _ in todo] + [path for _, path in done]
        index = write_index(out.out_dir, [p for p in paths if p.exists()])
        summary = {
            "root": str(root),
            "out_dir": str(out.out_dir),
            "clips": summaries,
            "resumed": [c[1] for c, _ in done],
            "splits": index["splits"],
            "seconds": time.perf_counter() - t0,
        }
        atomic_write(out.path("import_summary.json"), summary)
    return summary
