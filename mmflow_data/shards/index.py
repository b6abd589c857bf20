"""The index of a shard folder: ``OUT/index.json`` lists every pair sample so that any
sample opens in O(1); the unfinished mark of a folder being written; and the inputs a
command reading a folder has, for the output rule."""

from __future__ import annotations

import json
from pathlib import Path

from ..files import atomic_write, safe_relative, without_tail
from .read import ShardFile, read_attrs
from .schema import READABLE_SCHEMA_VERSIONS, SCHEMA_VERSION, ShardAttrs, ShardError, version_fault

INDEX_FILE = "index.json"
#: Present in a shard folder while a run that writes it (prepare, import) has not finished:
#: its index, if any, does not describe the folder, and readers refuse it.
UNFINISHED_MARKER = ".unfinished"


def shard_root(shard: Path) -> Path | None:
    """The shard folder (the nearest folder with INDEX_FILE) that holds ``shard``, or None."""
    shard = Path(shard)
    return next((p for p in [shard.parent, *shard.parents] if (p / INDEX_FILE).is_file()), None)


def shard_inputs(root: Path, files=None) -> list[Path]:
    """Everything a command that reads the shards of ``root`` reads, for the output rule:
    the folder, its index, every shard file (or those of ``files``, relative) and each
    one's raw source folder."""
    root = Path(root)
    rels = sorted({s["file"] for s in load_index(root)["samples"]}) if files is None else list(files)
    out = [root, root / INDEX_FILE]
    for rel in rels:
        out += [root / rel, *raw_sources(read_attrs(root / rel))]
    return out


def raw_sources(attrs: ShardAttrs) -> list[Path]:
    """The raw data a shard was made from, for the output rule: its source folder and the
    dataset around it (the source less the sequence's folders, and for milliFlow the split's
    folder too), where the source path ends in the sequence. A hand-edited source of ``/``
    or a relative one is left out: it names no dataset."""
    if not attrs.source_path:
        return []
    source = Path(attrs.source_path)
    dataset = without_tail(source, attrs.sequence)
    if dataset is not None and attrs.source_format == "milliflow":
        dataset = dataset.parent
    return [p for p in (source, dataset) if p is not None and p.is_absolute() and p != Path(p.anchor)]


def shard_samples(path: Path, rel: str) -> list[dict]:
    """Index entries of one shard: every frame with flow whose K+1 frame exists."""
    sf = ShardFile(path)
    try:
        split, seq = sf.h5.attrs["split"], sf.h5.attrs["sequence"]
        return [
            {
                "split": str(split),
                "sequence": str(seq),
                "file": rel,
                "k": int(k),
                "points": sf.count(k),
                "points_next": sf.count(k + 1),
            }
            for k, flow in zip(sf.ks, sf.has_flow)
            if flow and (k + 1) in sf
        ]
    finally:
        sf.close()


def mark_unfinished(out_dir: Path, command: str) -> None:
    """Mark a shard folder as being written by ``command`` until ``write_index`` ends the
    run: a run that dies (a full disk, a kill) leaves the mark, and readers refuse the folder."""
    atomic_write(Path(out_dir) / UNFINISHED_MARKER, f"{command} started and has not finished\n")


def write_index(out_dir: Path, shard_files: list[Path]) -> dict:
    """Rebuild ``index.json`` from the given complete shards (atomically), the last write
    of a run: it removes the folder's unfinished mark."""
    out_dir = Path(out_dir)
    samples = []
    for p in sorted(shard_files):
        samples += shard_samples(p, str(p.relative_to(out_dir)))
    index = {
        "schema_version": SCHEMA_VERSION,
        "samples": samples,
        "splits": {s: sum(1 for x in samples if x["split"] == s) for s in sorted({x["split"] for x in samples})},
    }
    atomic_write(out_dir / INDEX_FILE, json.dumps(index, indent=0))
    (out_dir / UNFINISHED_MARKER).unlink(missing_ok=True)
    return index


#: Keys and types every index sample must have.
_SAMPLE_KEYS = {"split": str, "sequence": str, "file": str, "k": int, "points": int, "points_next": int}


def load_index(out_dir: Path) -> dict:
    """The index of a shard folder, checked: ShardError naming the file when it is
    missing, not JSON, of another version, or not shaped as this package writes it."""

    p = Path(out_dir) / INDEX_FILE
    mark = Path(out_dir) / UNFINISHED_MARKER
    if mark.is_file():
        started = mark.read_text(errors="replace").split(" started")[0].strip()[:40] or "the run writing it"
        raise ShardError(f"{out_dir}: {started} did not finish writing this folder; run it again to resume")
    if not p.is_file():
        raise ShardError(f"{out_dir}: no {INDEX_FILE}; is this a shard folder written by 'mmflow prepare'?")
    try:
        index = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ShardError(f"{p}: not valid JSON ({str(exc)[:80]}); re-run 'mmflow prepare'") from None
    if not isinstance(index, dict) or not isinstance(index.get("samples"), list):
        raise ShardError(f"{p}: not a shard index (expected an object with a 'samples' list)")
    for i, smp in enumerate(index["samples"]):
        bad = not isinstance(smp, dict) or any(
            not isinstance(smp.get(k), t) or isinstance(smp.get(k), bool) for k, t in _SAMPLE_KEYS.items()
        )
        if bad:
            raise ShardError(f"{p}: sample {i} is malformed (expected {', '.join(_SAMPLE_KEYS)})")
        try:
            safe_relative(smp["file"], "shard file")
        except ValueError as exc:
            raise ShardError(f"{p}: sample {i}: {exc}") from None
    seen = set()
    for smp in index["samples"]:
        key = (smp["file"], smp["k"])
        if key in seen:
            raise ShardError(
                f"{p}: lists pair {smp['k']} of {smp['file']} twice (an edited index would count it "
                "twice); re-run 'mmflow prepare' to rebuild it"
            )
        seen.add(key)
    fault = version_fault(index.get("schema_version"), "shard", READABLE_SCHEMA_VERSIONS)
    if fault:
        raise ShardError(f"{p}: {fault}")
    return index


def index_problem(f: ShardFile, entries: list[dict]) -> str | None:
    """What the index entries of one shard file say that the file does not hold (its
    sequence, split, a pair or a point count), or None."""
    for key in ("sequence", "split"):
        held = str(f.h5.attrs.get(key))
        if held != entries[0][key]:
            return f"holds {key} {held!r}, but {INDEX_FILE} lists it as {entries[0][key]!r}"
    for s in entries:
        k = s["k"]
        if k not in f or k + 1 not in f:
            return f"{INDEX_FILE} lists pair {k}, but the file has no frame {k if k not in f else k + 1}"
        held = (f.count(k), f.count(k + 1))
        if held != (s["points"], s["points_next"]):
            return (
                f"{INDEX_FILE} gives pair {k} {s['points']} and {s['points_next']} points, "
                f"the file holds {held[0]} and {held[1]}"
            )
    return None
