"""Atomic, checksummed checkpoints: nothing half-written is ever visible, corruption is detected.

``save_checkpoint`` writes ``path.tmp``, fsyncs, records the sha256 in ``path.sha256`` and renames
both into place; ``load_checkpoint`` recomputes the digest and refuses a mismatch.

The two renames are not one atomic step: a process killed between them leaves the new digest next
to the old checkpoint, with the complete new checkpoint still in ``path.tmp``. ``load_checkpoint``
recognises that state (``path.tmp`` matches the recorded digest) and finishes the rename, so a kill
at any point leaves either the old or the new checkpoint loadable, never neither.
"""
from __future__ import annotations

import hashlib
import os

import torch


class CorruptCheckpointError(RuntimeError):
    """A checkpoint whose bytes do not match its recorded sha256."""


def sha256_file(path) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_checkpoint(state: dict, path: str) -> str:
    """Write ``state`` (anything ``torch.save`` takes) to ``path`` atomically; returns path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    digest = sha256_file(tmp)
    with open(path + ".sha256.tmp", "w") as f:
        f.write(digest + "\n")
    os.replace(path + ".sha256.tmp", path + ".sha256")
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str, map_location="cpu") -> dict:
    """Load a checkpoint written by ``save_checkpoint``, verifying its checksum."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint at {path!r}")
    digest_file = path + ".sha256"
    if os.path.exists(digest_file):
        expected = open(digest_file).read().strip()
        actual = sha256_file(path)
        tmp = path + ".tmp"
        if actual != expected and os.path.exists(tmp) and sha256_file(tmp) == expected:
            os.replace(tmp, path)  # killed between the two renames of save_checkpoint: roll forward
            actual = expected
        if actual != expected:
            raise CorruptCheckpointError(
                f"checkpoint {path!r} is corrupted: sha256 {actual[:12]}... != recorded {expected[:12]}..."
            )
    return torch.load(path, map_location=map_location, weights_only=False)
