"""Checkpoint manifests: the SHA-256 and size of every file of a checkpoint, written last, checked before it is loaded.

Neither safetensors nor ``torch.save`` reads a checksum back (torch's zip records carry a CRC-32 that its reader does
not check), so a byte flipped inside a tensor's data loads without error. ``manifest.json`` closes that gap: every file
under the checkpoint directory (``model/``, ``trainer_state.pt``, every process's DCP shards under ``sharded/``) is
listed with its size and SHA-256, and :func:`mismatch` names the first file that is missing, added, of another size or
of other bytes. Sizes are compared before anything is hashed, so a truncated file is found without reading the others.

:func:`write_manifest` hashes the files once they are all written (under FSDP2, on the main process, after DCP's save
has gathered every process's write results) and writes the manifest under a temporary name, fsynced, then renamed: a
manifest that exists is complete. The checkpoint directory is then renamed into place as a whole
(:func:`grpo_lm.checkpoints.write_checkpoint`).

Hashing is not free (docs/failures.md gives the figure), so this process remembers what it found of each checkpoint
(:func:`remember`, :func:`known`): the rotation of ``save_total_limit`` reuses the verdict while no file of the
checkpoint has changed its size or modification time, instead of hashing the checkpoints it keeps at every save.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

MANIFEST = "manifest.json"
"""The manifest's name, at the top of the checkpoint directory."""
FORMAT = 1
"""The manifest's layout: ``{"format": 1, "algorithm": "sha256", "files": {relative path: {"size": n, "sha256": hex}}}``."""

Signature = tuple[tuple[str, int, int], ...]
_verdicts: dict[Path, tuple[Signature, bool]] = {}
"""What this process found of each checkpoint directory (intact or not), with the files' sizes and times when it did."""


def sha256(path: Path) -> str:
    """The file's SHA-256, as hex, read in blocks (never whole into memory)."""
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _files(directory: Path) -> dict[str, Path]:
    """Every file under ``directory`` but the manifest (and its temporary), by its path relative to it, in sorted order."""
    skip = {MANIFEST, MANIFEST + ".tmp"}
    found = {p.relative_to(directory).as_posix(): p for p in directory.rglob("*") if p.is_file()}
    return {rel: found[rel] for rel in sorted(found) if rel not in skip}


def _fsync(path: Path, flags: int = os.O_RDONLY) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_manifest(directory: Path) -> None:
    """Write ``directory/manifest.json`` listing every other file under ``directory`` with its size and SHA-256.

    Call it once every file is written: it goes to a temporary name, is fsynced and renamed, and the directory is fsynced,
    so the manifest is the last thing written and is never seen half written.
    """
    entries = {rel: {"size": p.stat().st_size, "sha256": sha256(p)} for rel, p in _files(directory).items()}
    tmp = directory / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps({"format": FORMAT, "algorithm": "sha256", "files": entries}, indent=1) + "\n")
    _fsync(tmp)
    os.replace(tmp, directory / MANIFEST)
    _fsync(directory)


def _listed(manifest: Path) -> dict[str, tuple[int, str]] | str:
    """The manifest's files as {relative path: (size, sha256)}, or what is wrong with it."""
    try:
        data = json.loads(manifest.read_text())
        if data.get("format") != FORMAT or data.get("algorithm") != "sha256":
            return f"is of an unknown format ({data.get('format')!r}, {data.get('algorithm')!r})"
        return {str(rel): (int(e["size"]), str(e["sha256"])) for rel, e in data["files"].items()}
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as exc:
        return f"is truncated or corrupt ({type(exc).__name__})"


def mismatch(directory: Path) -> tuple[Path, str] | None:
    """The first file of ``directory`` that is not as its ``manifest.json`` lists it, and what is wrong (a phrase that follows
    the file's name: "is missing", ...), or None when every file is; the answer is remembered (:func:`known`).

    Checked in this order, the cheap checks first: the manifest reads; no listed file is missing; no file is unlisted
    (one added later could change what loads, as an index file beside the weights would); every size; every SHA-256.
    """
    manifest = directory / MANIFEST
    found = _check(directory, manifest) if manifest.is_file() else (manifest, "is missing")
    remember(directory, found is None)
    return found


def _check(directory: Path, manifest: Path) -> tuple[Path, str] | None:
    listed = _listed(manifest)
    if isinstance(listed, str):
        return manifest, listed
    files = _files(directory)
    for rel in sorted(listed.keys() - files.keys()):
        return directory / rel, "is missing"
    for rel in sorted(files.keys() - listed.keys()):
        return files[rel], f"is not in {MANIFEST} (it was added after the checkpoint was written)"
    for rel, path in files.items():
        if (size := path.stat().st_size) != listed[rel][0]:
            return path, f"is truncated or corrupt ({size} bytes, where {MANIFEST} lists {listed[rel][0]})"
    for rel, path in files.items():
        if sha256(path) != listed[rel][1]:
            return path, f"is corrupt (its SHA-256 is not the one {MANIFEST} lists)"
    return None


def _signature(directory: Path) -> Signature:
    """Every file's relative path, size and modification time: what must not have changed for a verdict to stand."""
    stats = {rel: p.stat() for rel, p in _files(directory).items()}
    manifest = directory / MANIFEST
    if manifest.is_file():
        stats[MANIFEST] = manifest.stat()
    return tuple((rel, s.st_size, s.st_mtime_ns) for rel, s in sorted(stats.items()))


def remember(directory: Path, intact: bool) -> None:
    """Record what this process found of ``directory``: intact (written or verified in full), or damaged."""
    _verdicts[directory.resolve()] = (_signature(directory), intact)


def known(directory: Path) -> bool | None:
    """What this process found of ``directory`` (:func:`remember`), or None if it never looked, or if a file has since
    appeared, gone, or changed its size or modification time."""
    verdict = _verdicts.get(directory.resolve())
    if verdict is None or verdict[0] != _signature(directory):
        return None
    return verdict[1]
