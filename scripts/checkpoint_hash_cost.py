"""What a checkpoint's manifest costs: SHA-256 of synthetic files the size of SmolLM2-135M's model.safetensors, 269 MB
(bf16) and 538 MB (fp32), from the page cache (as a checkpoint just written is) and from disk.

    .venv/bin/python scripts/checkpoint_hash_cost.py

docs/failures.md ("What the hashing costs") gives the figures it printed.
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from grpo_lm.manifests import mismatch, sha256, write_manifest


def best_of_3(fn: Callable[[], object]) -> float:
    times = []
    for _ in range(3):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    root = Path(tempfile.mkdtemp())
    try:
        for size_mb in (269, 538):
            folder = root / f"checkpoint-{size_mb}"
            folder.mkdir()
            weights = folder / "model.safetensors"
            with weights.open("wb") as f:
                for _ in range(size_mb):
                    f.write(os.urandom(1 << 20))
            os.sync()
            gb = size_mb * 2**20 / 1e9
            for label, fn, arg in (("sha256 (page cache)", sha256, weights), ("write_manifest", write_manifest, folder),
                                   ("mismatch (verify)", mismatch, folder)):
                seconds = best_of_3(functools.partial(fn, arg))
                print(f"{size_mb} MB {label}: best of 3 {seconds * 1000:.0f} ms = {seconds * 1000 / gb:.0f} ms/GB")
            fd = os.open(weights, os.O_RDONLY)  # drop the file from the page cache, then read it from disk once
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            os.close(fd)
            t = time.perf_counter()
            sha256(weights)
            cold = time.perf_counter() - t
            print(f"{size_mb} MB sha256 from disk: {cold * 1000:.0f} ms = {cold * 1000 / gb:.0f} ms/GB")
    finally:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
