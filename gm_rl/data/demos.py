"""Demonstration datasets: record expert episodes, write them atomically, load them for BC.

On-disk layout (``FORMAT_VERSION`` 1)::

    <root>/dataset.json                 collection config + versions + last summary
    <root>/episodes/000123/             one complete episode (dir name = seed index i, seed = base_seed + i)
        meta.json                       env id, rig, image size, seed, num_subtasks, length, success,
                                        versions, codecs, sha256 of every other file
        steps/...                       TensorDict.memmap_ of the T steps, compact dtypes
        final/...                       TensorDict.memmap_ of the final next-observation (batch [])
        strings.json                    {"instructions": [...]} unique instruction strings
    <root>/episodes/000124.failed.json  a seed index whose expert episode failed (--only-success)
    <root>/episodes/.tmp-*              an episode being written (or left by a killed run; never read)

``steps`` [T] holds, for step t: every observation key of the env's spec (``obs/*``, ``task/*``,
``privileged/*``, ``success``) as the env gave them *before* the action, ``action``, and from
``("next", ...)`` only ``reward``, ``done``, ``terminated``, ``truncated``, ``success`` and
``("task","subtask_done")``. The next observation of step t is the observation of step t+1; the
next observation of the last step is ``final`` (not an extra row, so every row has an action).
``episode_id`` int64 [T] (= i) and ``step`` int64 [T] (0..T-1) index the rows.

Compact codecs (decoded back to DESIGN section 4 dtypes on load):
``obs/depth`` float32 m -> uint16 mm (0 = no hit, inf/nan -> 0, clamped at 65.535 m);
every ``*segmentation`` int64 -> int16; ``("task","instruction")`` str -> ``("task",
"instruction_index")`` int16 [T] into ``strings.json``. rgb stays uint8, the rest keeps its dtype.
Bytes per step at three_view 128x128: 442.9 KB measured (rgb 147 KB, depth 98 KB, two segmentations 98 KB
each, the rest < 1 KB), against ~1.13 MB in DESIGN dtypes; ``DemoDataset.bytes_per_step`` measures it.

Writes are atomic against a killed process: an episode is recorded in memory, memmapped into
``.tmp-*``, checksummed and renamed into place. There is no fsync (it cost ~0.7 s per episode
here), so a power loss may leave a complete-looking episode with bad bytes: the checksums catch
it on load. One collection per dataset at a time.
"""
from __future__ import annotations

import functools
import json
import logging
import os
import pickle
import re
import shutil
import signal
import time
import uuid
from pathlib import Path

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp

from gm_rl.checkpoint import sha256_file

FORMAT_VERSION = 1
EPISODE_DIR = re.compile(r"^\d{6}$")
NEXT_KEYS = ("reward", "done", "terminated", "truncated", "success", ("task", "subtask_done"))
INSTRUCTION = ("task", "instruction")
INSTRUCTION_INDEX = ("task", "instruction_index")
DEPTH_SCALE = 1000.0  # uint16 millimetres
EXECUTED = "executed_action"  # with record_episode(label_key=...): the action the env executed
log = logging.getLogger(__name__)


class CorruptEpisodeError(RuntimeError):
    """An episode on disk whose files do not match the checksums in its ``meta.json``."""


# ---------------------------------------------------------------------------- versions / paths
def versions() -> dict:
    """Package versions recorded in every ``meta.json`` and ``dataset.json``."""
    import mani_skill
    import tensordict
    import torchrl

    import gm_rl

    return dict(
        gm_rl=gm_rl.__version__, torch=torch.__version__, torchrl=torchrl.__version__,
        tensordict=tensordict.__version__, mani_skill=mani_skill.__version__,
    )


def episode_name(index: int) -> str:
    return f"{index:06d}"


def episodes_dir(root) -> Path:
    return Path(root) / "episodes"


def _key_str(key) -> str:
    return "/".join(key) if isinstance(key, tuple) else key


def _write_json(path: Path, obj) -> None:
    """Write ``obj`` to ``path`` atomically (temp file + rename), so readers never see half a file."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True))
    os.replace(tmp, path)


# ---------------------------------------------------------------------------- codecs
def codecs_for(td: TensorDictBase) -> dict:
    """Codec name per key (``"a/b"`` strings) for the compact on-disk form of ``td``."""
    out = {}
    for key in td.keys(True, True):
        leaf = key[-1] if isinstance(key, tuple) else key
        value = td.get(key)
        if not isinstance(value, torch.Tensor):
            continue
        if leaf == "depth" and value.is_floating_point():
            out[_key_str(key)] = "depth_mm_uint16"
        elif leaf == "segmentation" and value.dtype == torch.int64:
            out[_key_str(key)] = "int16"
    return out


def _split(name: str):
    parts = tuple(name.split("/"))
    return parts if len(parts) > 1 else parts[0]


def encode(td: TensorDictBase, codecs: dict) -> TensorDictBase:
    """Compact copy of ``td`` (any batch shape): depth -> uint16 mm, segmentation -> int16."""
    td = td.clone(False)
    for name, codec in codecs.items():
        key = _split(name)
        value = td.get(key)
        if codec == "depth_mm_uint16":
            mm = torch.nan_to_num(value * DEPTH_SCALE, nan=0.0, posinf=0.0, neginf=0.0)
            td.set(key, mm.round().clamp_(0, 65535).to(torch.int32).to(torch.uint16))
        elif codec == "int16":
            if value.numel() and (value.min() < -32768 or value.max() > 32767):
                raise ValueError(f"{name}: ids outside int16 range, cannot store compactly")
            td.set(key, value.to(torch.int16))
    return td


def decode(td: TensorDictBase, codecs: dict) -> TensorDictBase:
    """Inverse of ``encode`` into fresh in-memory tensors: float32 metres, int64 ids."""
    # copy(): new structure, shared tensors (torch has no clone kernels for uint16); every
    # decoded entry is then replaced by a new tensor, so ``td`` itself is never modified.
    td = td.to_tensordict() if td.is_memmap() else td.copy()
    for name, codec in codecs.items():
        key = _split(name)
        if key not in td.keys(True, True):
            continue
        value = td.get(key)
        if codec == "depth_mm_uint16":
            # & 0xFFFF also accepts the int16 bit-view that replay-buffer storages hold
            td.set(key, (value.to(torch.int32) & 0xFFFF).to(torch.float32) / DEPTH_SCALE)
        elif codec == "int16":
            td.set(key, value.to(torch.int64))
    return td


def strings_to_non_tensor(strings: list, batch_size) -> NonTensorData | NonTensorStack:
    """A flat list of ``prod(batch_size)`` strings as non-tensor data of shape ``batch_size``."""
    if len(batch_size) == 0:
        return NonTensorData(strings[0])
    if len(batch_size) == 1:
        return NonTensorStack.from_list(list(strings))
    n = len(strings) // batch_size[0]
    return NonTensorStack(*[strings_to_non_tensor(strings[i * n:(i + 1) * n], batch_size[1:]) for i in range(batch_size[0])])


def attach_instructions(td: TensorDictBase, tables: dict) -> TensorDictBase:
    """Replace ``("task","instruction_index")`` by the strings; ``tables[episode_id]`` lists them."""
    if INSTRUCTION_INDEX not in td.keys(True, True):
        return td
    ids = td.get("episode_id").reshape(-1).tolist()
    idx = td.get(INSTRUCTION_INDEX).reshape(-1).tolist()
    strings = [tables[e][k] for e, k in zip(ids, idx)]
    td.set(INSTRUCTION, strings_to_non_tensor(strings, td.batch_size))
    return td.exclude(INSTRUCTION_INDEX)


# ---------------------------------------------------------------------------- recording
def observation_keys(env) -> list:
    """The env's observation keys to store: everything in its spec except the Gaussian memory."""
    return [k for k in env.observation_spec.keys(True, True) if not (isinstance(k, tuple) and k[0] == "memory")]


def _unbatch(td: TensorDictBase) -> TensorDictBase:
    """A single-env step [1] -> [] (make_env with num_envs=1 has batch [1])."""
    return td.squeeze(0) if td.batch_dims == 1 and td.batch_size[0] == 1 else td


def record_episode(env, policy, *, max_steps: int | None = None, label_key=None):
    """Run one episode from a reset (seed the env first) and keep it compact as it goes.

    ``label_key``: store ``td[label_key]`` as each row's ``"action"`` (the BC target) and the action
    the env executed as ``"executed_action"`` (DAgger: ``gm_rl.data.dagger``); None stores the
    executed action as ``"action"``.

    Returns ``(steps [T] TensorDict, final [] TensorDict, instructions list[str], codecs dict)``.
    Rows are encoded each step (no second copy of the next observation), so memory grows by
    ~bytes_per_step per step rather than ~2.3 MB (obs + next obs in DESIGN dtypes).
    """
    keys = [k for k in observation_keys(env) if k != INSTRUCTION]
    max_steps = max_steps or env.max_episode_steps
    if not max_steps:
        raise ValueError("record_episode needs max_steps when the env has no max_episode_steps")
    td = env.reset()
    rows, strings, codecs = [], [], None
    for _ in range(max_steps):
        td = env.step(policy(td))
        nxt = td.get("next")
        if label_key is None:
            row = _unbatch(td.select(*keys, "action"))
        else:
            row = _unbatch(td.select(*keys, label_key).rename_key_(label_key, "action"))
            row.set(EXECUTED, _unbatch(td.select("action")).get("action"))
        row.set("next", _unbatch(nxt.select(*NEXT_KEYS, strict=False)))
        codecs = codecs if codecs is not None else codecs_for(row)
        strings.append(_unbatch_string(td.get(INSTRUCTION)))
        rows.append(encode(row, codecs))
        if td.get(("next", "done")).any():
            break
        td = step_mdp(td)
    final = _unbatch(nxt.select(*keys))
    final_string = _unbatch_string(nxt.get(INSTRUCTION))
    steps, instructions = _index_rows(rows, strings, final_string)
    final.set(INSTRUCTION_INDEX, torch.tensor(instructions.index(final_string), dtype=torch.int16))
    return steps, encode(final, codecs), instructions, codecs


def _unbatch_string(value) -> str:
    """The one instruction of a single-env step (str, NonTensorData or a [1] NonTensorStack)."""
    for _ in range(4):
        if isinstance(value, str):
            return value
        value = value.tolist() if hasattr(value, "tolist") else value
        value = value[0] if isinstance(value, (list, tuple)) else value
    raise TypeError(f"expected one instruction string per step, got {type(value).__name__}")


def _index_rows(rows: list, strings: list, final_string: str):
    """Stack rows into [T], add ids and per-step instruction indices into the unique strings."""
    instructions = list(dict.fromkeys(strings + [final_string]))
    steps = torch.stack(rows)
    T = steps.batch_size[0]
    steps.set("step", torch.arange(T, dtype=torch.int64))
    steps.set(INSTRUCTION_INDEX, torch.tensor([instructions.index(s) for s in strings], dtype=torch.int16))
    return steps, instructions


# ---------------------------------------------------------------------------- writing
def _data_files(ep_dir: Path) -> list:
    """Every file of an episode except its ``meta.json`` (which holds their checksums)."""
    return sorted(p for p in ep_dir.rglob("*") if p.is_file() and p.relative_to(ep_dir) != Path("meta.json"))


def write_episode(root, index: int, steps, final, instructions: list, codecs: dict, meta: dict) -> Path:
    """Write episode ``index`` to ``<root>/episodes/000index`` atomically; return its dir.

    ``steps`` [T] and ``final`` [] are compact (``record_episode``); ``meta`` adds to the recorded
    fields (env id, rig, seed, ...). Everything goes into a ``.tmp-*`` dir that is renamed into
    place only when complete; if the episode already exists, the new copy is discarded.
    """
    ep_root = episodes_dir(root)
    ep_root.mkdir(parents=True, exist_ok=True)
    final_dir = ep_root / episode_name(index)
    tmp = ep_root / f".tmp-{episode_name(index)}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    steps = steps.clone(False).set("episode_id", torch.full(steps.batch_size, index, dtype=torch.int64))
    steps.memmap(tmp / "steps")  # memmap (a copy), not memmap_: the caller's tensors stay in RAM
    final.memmap(tmp / "final")
    (tmp / "strings.json").write_text(json.dumps({"instructions": instructions}))
    files = {str(p.relative_to(tmp)): sha256_file(p) for p in _data_files(tmp)}
    step_bytes = sum((tmp / f).stat().st_size for f in files if f.startswith("steps/") and f.endswith(".memmap"))
    full_meta = dict(
        format_version=FORMAT_VERSION, index=index, length=int(steps.batch_size[0]), codecs=codecs,
        bytes_per_step=step_bytes / max(int(steps.batch_size[0]), 1), versions=versions(),
        created=time.strftime("%Y-%m-%dT%H:%M:%S"), checksums={"algo": "sha256", "files": files},
    )
    full_meta.update(meta)
    (tmp / "meta.json").write_text(json.dumps(full_meta, indent=1, sort_keys=True))
    return _commit(tmp, final_dir)


def _commit(tmp: Path, final_dir: Path) -> Path:
    """Rename the finished temp dir into place (atomic on one filesystem)."""
    try:
        os.rename(tmp, final_dir)
    except OSError:
        if not (final_dir / "meta.json").exists():
            raise
        shutil.rmtree(tmp)  # written meanwhile by another run: keep the first copy, no duplicates
    return final_dir


def write_failure(root, index: int, info: dict) -> None:
    """Record that seed index ``index`` gave a failed episode, so a rerun does not retry it."""
    ep_root = episodes_dir(root)
    ep_root.mkdir(parents=True, exist_ok=True)
    _write_json(ep_root / f"{episode_name(index)}.failed.json", info)


def completed_indices(root) -> set:
    """Seed indices already settled on disk: written episodes and recorded failures."""
    ep_root = episodes_dir(root)
    if not ep_root.is_dir():
        return set()
    done = {int(p.name) for p in ep_root.iterdir() if EPISODE_DIR.match(p.name) and (p / "meta.json").exists()}
    done |= {int(p.name.split(".")[0]) for p in ep_root.glob("*.failed.json")}
    return done


def remove_stale_temp(root) -> int:
    """Delete ``.tmp-*`` dirs left by killed runs; returns how many. Call with no writer running."""
    ep_root = episodes_dir(root)
    stale = list(ep_root.glob(".tmp-*")) if ep_root.is_dir() else []
    for path in stale:
        shutil.rmtree(path, ignore_errors=True)
    return len(stale)


def verify_episode(ep_dir: Path, meta: dict) -> None:
    """Raise ``CorruptEpisodeError`` naming the file whose sha256 differs from ``meta.json``."""
    expected = meta["checksums"]["files"]
    present = {str(p.relative_to(ep_dir)) for p in _data_files(ep_dir)}
    for rel in sorted(set(expected) | present):
        if rel not in present or rel not in expected:
            state = "missing" if rel not in present else "not listed in meta.json"
            raise CorruptEpisodeError(f"episode {ep_dir}: file {rel} is {state}; delete the episode dir and rerun collect_demos")
        got = sha256_file(ep_dir / rel)
        if got != expected[rel]:
            raise CorruptEpisodeError(
                f"episode {ep_dir}: file {rel} is corrupted (sha256 {got[:12]}..., meta.json says "
                f"{expected[rel][:12]}...); delete the episode dir and rerun collect_demos to rewrite it"
            )


# ---------------------------------------------------------------------------- loading
class DemoDataset:
    """Read-only view of a demonstration dataset written by ``collect_demos``.

    Episodes are addressed by position ``i`` in ``range(len(ds))`` (sorted by seed index;
    ``ds.indices[i]`` is the seed index, also the rows' ``episode_id``). Files are memory-mapped
    and each episode's checksums are verified the first time it is read (``verify=False`` skips).
    Everything returned is decoded to DESIGN section 4 dtypes (float32 metres, int64 ids, str
    instructions).
    """

    def __init__(self, path, *, verify: bool = True):
        self.root = Path(path)
        if not episodes_dir(self.root).is_dir():
            raise FileNotFoundError(f"{self.root} is not a demo dataset (no episodes/ dir)")
        names = sorted(p.name for p in episodes_dir(self.root).iterdir() if EPISODE_DIR.match(p.name))
        self._dirs = [episodes_dir(self.root) / n for n in names if (episodes_dir(self.root) / n / "meta.json").exists()]
        self.metas = [json.loads((d / "meta.json").read_text()) for d in self._dirs]
        self.indices = [m["index"] for m in self.metas]
        self.verify = verify
        self._raw, self._tables = {}, {}
        info = self.root / "dataset.json"
        self.info = json.loads(info.read_text()) if info.exists() else {}

    def __len__(self) -> int:
        return len(self._dirs)

    def __repr__(self) -> str:
        return f"DemoDataset({str(self.root)!r}, episodes={len(self)}, steps={self.num_steps})"

    @property
    def num_steps(self) -> int:
        return sum(m["length"] for m in self.metas)

    @property
    def bytes_per_step(self) -> float:
        """Mean on-disk bytes of one step row (the ``steps/*.memmap`` files; json side files excluded)."""
        total = sum(m["bytes_per_step"] * m["length"] for m in self.metas)
        return total / max(self.num_steps, 1)

    # -------------------------------------------------------------- raw access
    def raw(self, i: int) -> TensorDictBase:
        """Episode ``i`` as stored: a memory-mapped compact TensorDict [T] (checked once)."""
        if i not in self._raw:
            if self.verify:
                verify_episode(self._dirs[i], self.metas[i])
            steps = TensorDict.load_memmap(self._dirs[i] / "steps")
            strings = json.loads((self._dirs[i] / "strings.json").read_text())["instructions"]
            self._raw[i] = steps
            self._tables[self.indices[i]] = strings
        return self._raw[i]

    def _decode(self, td: TensorDictBase, i: int) -> TensorDictBase:
        return attach_instructions(decode(td, self.metas[i]["codecs"]), self._tables)

    # -------------------------------------------------------------- episodes
    def episode(self, i: int) -> TensorDictBase:
        """Episode ``i`` decoded: TensorDict [T] (obs/task/privileged keys, action, next/...)."""
        return self._decode(self.raw(i), i)

    def final_observation(self, i: int) -> TensorDictBase:
        """The next-observation of episode ``i``'s last step: TensorDict [] (DESIGN dtypes)."""
        self.raw(i)
        final = decode(TensorDict.load_memmap(self._dirs[i] / "final"), self.metas[i]["codecs"])
        final.set("episode_id", torch.tensor(self.indices[i]))
        return attach_instructions(final, self._tables).exclude("episode_id")

    def episodes(self, num_subtasks=None) -> list:
        """Positions of the episodes whose ``num_subtasks`` is ``num_subtasks`` (int or list; None = all)."""
        if num_subtasks is None:
            return list(range(len(self)))
        wanted = {int(num_subtasks)} if isinstance(num_subtasks, int) else {int(k) for k in num_subtasks}
        return [i for i, m in enumerate(self.metas) if m.get("num_subtasks") in wanted]

    # -------------------------------------------------------------- slices
    def sample_slices(self, batch_size: int, seq_len: int, num_subtasks=None, generator=None) -> TensorDictBase:
        """Random windows of ``seq_len`` consecutive steps: TensorDict [B, T] with ``mask`` bool [B, T].

        Windows lie fully inside an episode (start uniform over the ``L - T + 1`` valid starts,
        episodes weighted by that count, so every window is equally likely). Only episodes
        shorter than ``seq_len`` are padded, by repeating their last step, with ``mask`` False
        on the padding (the convention of TorchRL's ``SliceSampler(output_layout="batch_time")``).
        """
        pool = self.episodes(num_subtasks)
        if not pool:
            raise ValueError(f"no episodes with num_subtasks={num_subtasks!r} in {self.root}")
        lengths = torch.tensor([self.metas[i]["length"] for i in pool])
        weights = (lengths - seq_len + 1).clamp(min=1).double()
        picks = torch.multinomial(weights, batch_size, replacement=True, generator=generator)
        windows = []
        for p in picks.tolist():
            length = int(lengths[p])
            start = int(torch.randint(max(length - seq_len, 0) + 1, (1,), generator=generator))
            windows.append(self._window(pool[p], start, seq_len, length))
        return torch.stack(windows)

    def _window(self, i: int, start: int, seq_len: int, length: int) -> TensorDictBase:
        t = torch.arange(start, start + seq_len)
        window = self._decode(self.raw(i)[t.clamp(max=length - 1)], i)
        return window.set("mask", t < length)

    def as_replay_buffer(self, batch_size: int, seq_len: int, num_subtasks=None, *, strict_length: bool = True, scratch_dir=None):
        """A TorchRL ``TensorDictReplayBuffer`` sampling [B, T] slices of the (filtered) episodes.

        The storage holds the compact steps (``LazyMemmapStorage`` under ``scratch_dir`` if given,
        else ``LazyTensorStorage`` in RAM); a ``SliceSampler`` on ``episode_id`` cuts windows of
        ``seq_len`` (``strict_length=False`` pads short episodes, masked as in ``sample_slices``)
        and a transform decodes each sample. ``rb.sample()`` returns [batch_size, seq_len].
        """
        from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
        from torchrl.data.replay_buffers import SliceSampler

        pool = self.episodes(num_subtasks)
        size = sum(self.metas[i]["length"] for i in pool)
        storage = LazyMemmapStorage(size, scratch_dir=scratch_dir) if scratch_dir else LazyTensorStorage(size)
        sampler = SliceSampler(slice_len=seq_len, traj_key="episode_id", strict_length=strict_length,
                               output_layout="batch_time", cache_values=True)
        rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size * seq_len,
                                    transform=_DecodeSample(self.metas[pool[0]]["codecs"], self._tables))
        for i in pool:
            rb.extend(_uint16_as_int16(self.raw(i).to_tensordict()))
        return rb


def _uint16_as_int16(td: TensorDictBase) -> TensorDictBase:
    """Reinterpret uint16 entries as int16 (same bits): torch cannot index_put uint16 into a storage."""
    return td.apply(lambda x: x.view(torch.int16) if x.dtype == torch.uint16 else x)


class _DecodeSample:
    """Replay-buffer transform: compact sample [B, T] -> DESIGN dtypes, instructions, ``mask``."""

    def __init__(self, codecs: dict, tables: dict):
        self.codecs, self.tables = codecs, tables

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        td = attach_instructions(decode(td, self.codecs), self.tables)
        # The sampler adds ("collector","mask") only after transforms run; its padding repeats an
        # episode's last step, so a padded position is one whose step id repeats the previous one.
        step = td.get("step")
        repeat = torch.zeros_like(step, dtype=torch.bool)
        repeat[..., 1:] = step[..., 1:] == step[..., :-1]
        return td.set("mask", ~repeat)


# ---------------------------------------------------------------------------- collection
CONFIG_KEYS = ("env_id", "cameras", "image_size", "seed", "num_subtasks", "only_success", "max_episode_steps", "control_mode",
               "revision")
"""dataset.json fields a rerun must match (so a resumed dataset is one consistent collection)."""


def task_class(env_id):
    """The env class registered as ``env_id`` with ManiSkill (the GM- tasks registered first), or None."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    import gm_rl.envs  # noqa: F401  (registers the GM- tasks)

    return REGISTERED_ENVS[env_id].cls if env_id in REGISTERED_ENVS else None


def revisions(env_id: str) -> dict:
    """{"task": r, "expert": r}: the revisions (``GMTaskEnv.revision``, ``ScriptedExpert.revision``) of
    ``env_id``'s registered task and expert (1 where either is not a GM class). A dataset records them,
    and one collected before ``revision`` existed counts as ``{"task": 1, "expert": 1}``."""
    from gm_rl.envs.experts import EXPERTS

    task = task_class(env_id)
    expert = EXPERTS.get(env_id)
    return {"task": int(getattr(task, "revision", 1)), "expert": int(getattr(expert, "revision", 1))}


def schedule(num_subtasks, index: int):
    """Sub-task count of seed index ``index``: None (task default), an int, or cycle a list."""
    if num_subtasks is None or isinstance(num_subtasks, int):
        return num_subtasks
    return int(num_subtasks[index % len(num_subtasks)])


def expert_policy(env, seed: int):
    """Default policy factory: the task's scripted expert (``make_expert``), fresh per episode."""
    from gm_rl.envs import make_expert

    return make_expert(env)


class RandomPolicy:
    """Uniform random actions in [-1, 1], seeded per episode (smoke runs, bytes-per-step checks)."""

    def __init__(self, env, seed: int):
        self.shape = env.action_spec.shape
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, td):
        return td.set("action", torch.rand(self.shape, generator=self.generator) * 2 - 1)


def random_policy(env, seed: int):
    return RandomPolicy(env, seed)


def _build_env(config: dict, k):
    from gm_rl.envs import make_env

    kwargs = dict(config.get("env_kwargs") or {})
    if k is not None:
        kwargs["num_subtasks"] = k
    if config.get("max_episode_steps"):
        kwargs["max_episode_steps"] = config["max_episode_steps"]
    return make_env(config["env_id"], cameras=config["cameras"], image_size=config["image_size"],
                    control_mode=config["control_mode"], **kwargs)


def collect_episode(env, config: dict, index: int, k) -> dict:
    """Record seed index ``index`` (seed = base seed + index) and write it or its failure record."""
    seed = config["seed"] + index
    env.set_seed(seed)
    policy = config["policy_factory"](env, seed)
    steps, final, instructions, codecs = record_episode(env, policy, label_key=config.get("label_key"))
    success = bool(steps.get(("next", "success"))[-1].any())
    length = int(steps.batch_size[0])
    result = dict(index=index, seed=seed, length=length, success=success, num_subtasks=k)
    if config["only_success"] and not success:
        write_failure(config["out"], index, result)
        return dict(result, written=False, bytes=0)
    meta = dict(env_id=config["env_id"], cameras=config["cameras"], camera_uids=list(getattr(env, "camera_uids", [])),
                image_size=list(env.image_size), control_mode=config["control_mode"], seed=seed, success=success,
                num_subtasks=int(steps.get(("task", "num_subtasks"))[0].item()), requested_num_subtasks=k)
    ep_dir = write_episode(config["out"], index, steps, final, instructions, codecs, meta)
    nbytes = json.loads((ep_dir / "meta.json").read_text())["bytes_per_step"] * length
    return dict(result, written=True, bytes=nbytes)


def run_worker(config: dict, indices: list, report) -> None:
    """Collect ``indices`` in this process, one env per sub-task count; ``report(result)`` after each."""
    by_k = {}
    for i in indices:
        by_k.setdefault(schedule(config["num_subtasks"], i), []).append(i)
    env = None
    try:
        for k, group in by_k.items():
            # build the next env before closing the last: closing a process's last SAPIEN env
            # tears down the renderer, and re-creating it costs ~13 s of CPU here
            previous, env = env, _build_env(config, k)
            if previous is not None:
                previous.close()
            for i in group:
                report(collect_episode(env, config, i, k))
    finally:
        if env is not None:
            env.close()


def _exit_with_parent(parent: int, period: float = 2.0) -> None:
    """Exit this worker when its parent dies: a parent killed by a signal never runs the
    ``finally`` that terminates its workers, and an orphan would keep collecting (and competing for
    the CPU) for hours."""
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)  # the episode in progress is in a .tmp directory, never read, cleaned on resume

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def _worker_main(config: dict, indices: list, conn) -> None:
    """Entry point of a spawned worker: results and any traceback go back through ``conn``, the
    write end of a pipe of its own (see ``_run_parallel`` for why not a shared queue)."""
    import traceback

    torch.set_num_threads(1)
    _exit_with_parent(os.getppid())
    try:
        run_worker(config, indices, lambda r: conn.send(("result", r)))
        conn.send(("finished", None))
    except BaseException:  # noqa: BLE001  the parent re-raises it with the worker's traceback
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def _open_dataset(config: dict) -> dict:
    """Create ``dataset.json`` or check that a resumed run matches the existing collection."""
    root = Path(config["out"])
    root.mkdir(parents=True, exist_ok=True)
    path = root / "dataset.json"
    mine = {k: config[k] for k in CONFIG_KEYS}
    mine["image_size"] = list(mine["image_size"]) if not isinstance(mine["image_size"], int) else mine["image_size"]
    if path.exists():
        info = json.loads(path.read_text())
        info["config"].setdefault("revision", {"task": 1, "expert": 1})
        clash = {k: (info["config"].get(k), v) for k, v in mine.items() if info["config"].get(k) != v}
        if clash:
            raise ValueError(f"{root} was collected with a different config (existing, requested): {clash}; use another --out")
        return info
    info = dict(format_version=FORMAT_VERSION, config=mine, policy=_qualname(config["policy_factory"]),
                versions=versions(), created=time.strftime("%Y-%m-%dT%H:%M:%S"), runs=[])
    _write_json(path, info)
    return info


def _qualname(fn) -> str:
    if isinstance(fn, functools.partial):
        return f"{_qualname(fn.func)}(**{fn.keywords})"
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"


def _split_work(todo: list, workers: int, num_subtasks) -> list:
    """Round-robin over indices sorted by sub-task count: balanced, and few env rebuilds per worker."""
    todo = sorted(todo, key=lambda i: (schedule(num_subtasks, i) or 0, i))
    return [chunk for chunk in (todo[w::workers] for w in range(workers)) if chunk]


class WorkerCrashError(RuntimeError):
    """A collection worker kept dying (signal, segfault, exit without reporting) past its restarts."""


def _exit_reason(code) -> str:
    if code is None:
        return "still running but its pipe closed"
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name} (exit code {code})"
        except ValueError:
            return f"killed by signal {-code} (exit code {code})"
    return f"exit code {code}"


def _result_from_disk(root, index: int) -> dict | None:
    """The ``collect_episode`` result of an index a dead worker settled on disk but never reported."""
    ep_dir = episodes_dir(root) / episode_name(index)
    if (ep_dir / "meta.json").exists():
        meta = json.loads((ep_dir / "meta.json").read_text())
        return dict(index=index, seed=meta["seed"], length=meta["length"], success=meta["success"],
                    num_subtasks=meta.get("requested_num_subtasks"), written=True,
                    bytes=meta["bytes_per_step"] * meta["length"])
    failed = episodes_dir(root) / f"{episode_name(index)}.failed.json"
    if failed.exists():
        return dict(json.loads(failed.read_text()), written=False, bytes=0)
    return None


class _Slot:
    """One chunk of seed indices and the worker process currently collecting what is left of it."""

    def __init__(self, chunk: list):
        self.remaining = list(chunk)  # in collection order; shrinks as results arrive
        self.restarts, self.proc, self.conn, self.done = 0, None, None, False


def _run_parallel(config: dict, chunks: list, on_result, max_restarts: int = 3) -> None:
    """Spawn one worker per chunk; forward results; re-raise the first worker error.

    A worker that dies without reporting all its indices (killed by a signal, a segfault in the
    simulator, any exit before ``"finished"``) is a fault, not a bug: the indices it settled on disk
    but never reported are read back from disk, its half-written ``.tmp-*`` episode is removed, and a
    new worker is spawned on the rest, at most ``max_restarts`` times per chunk; then
    ``WorkerCrashError`` names the indices left and the exit code. A Python exception inside the
    collection is reported by the worker and re-raised here at once (a bug: a restart would repeat it).

    Each worker has a pipe of its own rather than one shared queue: a worker killed while holding a
    shared queue's write lock would block every other worker's reports forever, and its end of a pipe
    closes when it dies, so the death shows up at once as EOF.
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    slots = [_Slot(chunk) for chunk in chunks]

    def start(slot: _Slot) -> None:
        reader, writer = ctx.Pipe(duplex=False)
        slot.proc = ctx.Process(target=_worker_main, args=(config, list(slot.remaining), writer), daemon=True)
        slot.proc.start()
        writer.close()  # the child holds the only write end now, so its death gives EOF here
        slot.conn = reader

    def settle(slot: _Slot) -> None:
        """The worker of ``slot`` is gone (EOF, or dead): account for its work, restart or give up."""
        slot.conn.close()
        slot.proc.join(timeout=10)
        if slot.proc.is_alive():  # its pipe broke but it runs on: stop it before another takes its indices
            slot.proc.kill()
            slot.proc.join(timeout=10)
        code, pid = slot.proc.exitcode, slot.proc.pid
        for path in episodes_dir(config["out"]).glob(f".tmp-*-{pid}-*"):
            shutil.rmtree(path, ignore_errors=True)  # its unfinished episode (only it wrote with its pid)
        for index in sorted(set(slot.remaining) & completed_indices(config["out"])):
            result = _result_from_disk(config["out"], index)  # written, then killed before reporting
            if result is not None:
                on_result(result)
                slot.remaining.remove(index)
        if not slot.remaining:
            slot.done = True
            return
        left = f"{len(slot.remaining)} seed indices {_short(slot.remaining)}"
        if slot.restarts >= max_restarts:
            raise WorkerCrashError(
                f"collection worker (pid {pid}) died, {_exit_reason(code)}, with {left} not collected, after "
                f"{slot.restarts} restart(s) of this chunk (max_restarts={max_restarts}); what is on disk is kept, "
                "rerun collect_demos to resume")
        slot.restarts += 1
        log.warning("collection worker (pid %s) died, %s, with %s left; restarting it (restart %d of %d)",
                    pid, _exit_reason(code), left, slot.restarts, max_restarts)
        start(slot)

    for slot in slots:
        start(slot)
    try:
        while not all(slot.done for slot in slots):
            active = {slot.conn: slot for slot in slots if not slot.done}
            ready = wait(list(active), timeout=5.0)
            for conn in ready:
                slot = active[conn]
                try:
                    kind, payload = conn.recv()
                except (EOFError, OSError, pickle.UnpicklingError):  # died (maybe mid-message)
                    settle(slot)
                    continue
                if kind == "result":
                    slot.remaining.remove(payload["index"])
                    on_result(payload)
                elif kind == "finished":
                    slot.done = True
                    conn.close()
                    slot.proc.join(timeout=30)
                else:
                    raise RuntimeError(f"collection worker failed:\n{payload}")
            if not ready:
                # EOF normally signals a death; this also covers a dead worker whose pipe end some
                # process of its own still holds open
                for slot in active.values():
                    if not slot.proc.is_alive() and not slot.conn.poll():
                        settle(slot)
    finally:
        for slot in slots:
            if slot.proc is not None and slot.proc.is_alive():
                slot.proc.terminate()
            if slot.proc is not None:
                slot.proc.join(timeout=30)


def _short(indices: list, limit: int = 20) -> str:
    shown = ", ".join(map(str, indices[:limit]))
    return f"[{shown}{', ...' if len(indices) > limit else ''}]"


def collect_demos(out, env_id: str, episodes: int, *, num_subtasks=None, cameras: str = "three_view", image_size=128,
                  workers: int = 2, seed: int = 0, only_success: bool = True, max_episode_steps: int | None = None,
                  control_mode: str = "pd_ee_delta_pose", policy_factory=expert_policy, env_kwargs: dict | None = None,
                  progress: bool = True, max_restarts: int = 3, label_key=None) -> dict:
    """Collect seed indices ``0..episodes-1`` of ``env_id`` into dataset ``out``; resumable.

    Seed index i always uses seed ``seed + i`` and sub-task count ``schedule(num_subtasks, i)``, so a
    rerun writes exactly the indices not yet on disk (neither an episode nor a failure record).
    ``workers=0`` collects in this process; otherwise ``workers`` spawned processes each build their
    own env. ``policy_factory(env, seed) -> policy`` must be picklable (a module-level function).
    A worker that dies (signal, segfault) is restarted on its unfinished indices, at most
    ``max_restarts`` times per worker's chunk (``WorkerCrashError`` after that); a Python exception
    in a worker is re-raised at once. ``label_key``: see ``record_episode`` (DAgger's expert labels).
    Returns the run summary (also appended to ``dataset.json``'s ``runs``).
    """
    config = dict(out=str(out), env_id=env_id, num_subtasks=num_subtasks, cameras=cameras, image_size=image_size,
                  seed=seed, only_success=only_success, max_episode_steps=max_episode_steps, control_mode=control_mode,
                  policy_factory=policy_factory, env_kwargs=env_kwargs, label_key=label_key, revision=revisions(env_id))
    start = time.time()
    info = _open_dataset(config)
    remove_stale_temp(out)
    todo = sorted(set(range(episodes)) - completed_indices(out))
    results = []
    bar = _progress(len(todo), progress, env_id)

    def on_result(result):
        results.append(result)
        bar.update(1)
        bar.set_postfix(ok=sum(r["success"] for r in results), steps=sum(r["length"] for r in results))

    try:
        if workers <= 0:
            run_worker(config, todo, on_result)
        else:
            _run_parallel(config, _split_work(todo, workers, num_subtasks), on_result, max_restarts)
    finally:
        bar.close()
    summary = _summarize(results, episodes - len(todo), time.time() - start, out)
    info = json.loads((Path(out) / "dataset.json").read_text())
    info["runs"].append(summary)
    _write_json(Path(out) / "dataset.json", info)
    return summary


def _progress(total: int, enabled: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=f"collect {desc}", unit="ep", disable=not enabled, dynamic_ncols=True)


def _summarize(results: list, skipped: int, wall: float, out) -> dict:
    written = [r for r in results if r["written"]]
    steps = sum(r["length"] for r in written)
    return dict(
        attempted=len(results), written=len(written), skipped_existing=skipped,
        unsuccessful=sorted(r["index"] for r in results if not r["success"]),
        success_rate=sum(r["success"] for r in results) / max(len(results), 1),
        steps=steps, bytes_per_step=sum(r["bytes"] for r in written) / max(steps, 1),
        dataset_episodes=len(DemoDataset(out, verify=False)), wall_s=round(wall, 2),
        finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
    )
