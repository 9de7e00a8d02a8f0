"""A disk cache of ``gm_rl.bc.cache_dataset``'s output: frozen-encoder outputs and replayed ghost banks.

Why: each training stage of ``recipes/chain.py`` caches the same demonstrations again, and on
``GM-PutBack-v1`` the encoder pass and the ghost replay (``gm_rl.ghost_replay``) take about 7 of
each stage's minutes on 2 cores. The encoder is frozen and its pixel sampling seeded, so a later
stage recomputes the same bytes; this module stores them once.

An entry is named by the sha256 of everything the output depends on (``cache_key``):

- the episodes: each one's ``meta.json`` (which holds the sha256 of every file of the episode) and
  the positions asked for, so a rewritten episode is a new entry;
- the state of the modules the pass runs (the frozen ``GaussianEncoder``, the ``TextEncoder``), the
  ghost radius, the config sections it reads (``encoder``, ``memory``, ``CACHE_POLICY_FIELDS``);
- the random state the encoder samples pixels with (its generator, else torch's global one) before
  the pass; the state after it is stored with the entry and restored on a hit, so a hit leaves the
  generator exactly where a miss would;
- the flags (relabel, expert inputs) and the source of ``gm_rl`` with ``gm_rl.envs`` and
  ``gm_rl.modules``: any code change is a miss, so a changed label or expert is never served stale.

Entries are written atomically (a temporary file, then a rename); one that cannot be read is
recomputed and rewritten. They are large (about the cached data's memory: ~5 GB for 240
three-view PutBack demonstrations); delete the folder to reclaim the disk.
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import os
from pathlib import Path
from typing import Callable

import torch

# what cache_episode and replay_ghosts read of PolicyConfig (the rest of the section, e.g. a head's
# loss weight, leaves the cached data unchanged and would only make later stages miss)
CACHE_POLICY_FIELDS = ("memory", "memory_type", "text_path", "horizon", "write_every", "pointer_ghosts")
PACKAGES = ("gm_rl", "gm_rl.envs", "gm_rl.modules")


def source_digest(packages=PACKAGES) -> str:
    """sha256 over every ``.py`` file (path and bytes) of ``packages``, found without importing them."""
    h = hashlib.sha256()
    for name in packages:
        spec = importlib.util.find_spec(name)
        for root in sorted(spec.submodule_search_locations or []):
            for path in sorted(Path(root).rglob("*.py")):
                h.update(str(path.relative_to(root)).encode())
                h.update(path.read_bytes())
    return h.hexdigest()


def _update_state(h, module) -> None:
    for name, value in sorted((module.state_dict() if module is not None else {}).items()):
        h.update(name.encode())
        if not isinstance(value, torch.Tensor):  # (a module's extra state)
            h.update(repr(value).encode())
            continue
        h.update(str((value.dtype, tuple(value.shape))).encode())
        h.update(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())


def rng_state(encoder) -> torch.Tensor:
    """The random state the encoder's pixel sampling draws from (uint8 tensor)."""
    generator = getattr(encoder, "generator", None)
    return generator.get_state() if generator is not None else torch.get_rng_state()


def set_rng_state(encoder, state: torch.Tensor) -> None:
    generator = getattr(encoder, "generator", None)
    if generator is not None:
        generator.set_state(state)
    else:
        torch.set_rng_state(state)


def cache_key(dataset, indices, *, encoder, text, ghost_radius, config: dict, flags: dict) -> str:
    """The entry name (sha256 hex) of ``cache_dataset(dataset, policy, indices, **flags)``.

    ``encoder``: the policy's GaussianEncoder (or None); ``text``: its TextEncoder; ``ghost_radius``:
    the goal pointer's (or None); ``config``: ``gm_rl.config.as_dict`` of the policy's config."""
    h = hashlib.sha256()
    episodes = [dataset.metas[i] for i in indices]
    h.update(json.dumps([list(indices), episodes], sort_keys=True, default=str).encode())
    _update_state(h, encoder)
    _update_state(h, text)
    read = dict(encoder=config["encoder"], memory=config["memory"], ghost_radius=ghost_radius,
                policy={k: config["policy"][k] for k in CACHE_POLICY_FIELDS}, flags=flags)
    h.update(json.dumps(read, sort_keys=True, default=str).encode())
    h.update(rng_state(encoder).numpy().tobytes())
    h.update(source_digest().encode())
    return h.hexdigest()


def cached(cache_dir, key: str, encoder, compute: Callable[[], list], progress: bool = True) -> list:
    """``compute()`` (a list of cached episodes [T_i]), or the entry ``<cache_dir>/<key>.pt`` where it
    exists; a miss writes the entry. The encoder's random state ends where ``compute`` leaves it."""
    path = Path(cache_dir) / f"{key}.pt"
    if path.exists():
        try:
            entry = torch.load(path, weights_only=False)
            set_rng_state(encoder, entry["rng_state_after"])
            if progress:
                print(f"episode cache: {len(entry['episodes'])} episodes from {path}")
            return entry["episodes"]
        except Exception as err:  # a half-copied or foreign file: recompute and replace it
            print(f"episode cache: {path} unreadable ({type(err).__name__}: {err}); recomputing it")
    episodes = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(dict(episodes=episodes, rng_state_after=rng_state(encoder)), tmp)
    os.replace(tmp, path)  # atomic: a killed write never leaves an entry that looks whole
    if progress:
        print(f"episode cache: wrote {path} ({path.stat().st_size / 2 ** 30:.2f} GiB)")
    return episodes
