"""``make_env``: any registered ManiSkill3 env id as a TorchRL env (DESIGN section 3)."""
from __future__ import annotations

import functools

import torch
from tensordict import LazyStackedTensorDict, TensorDictBase
from torchrl.envs import EnvBase, ParallelEnv

from gm_rl.envs.maniskill_env import ManiSkillEnv, lookup_env_spec
from gm_rl.envs.rigs import check_image_size, check_rig


def make_env(
    env_id: str,
    *,
    num_envs: int = 1,
    cameras: str = "three_view",
    image_size=128,
    sim_backend: str = "cpu",
    render_backend: str | None = None,
    control_mode: str = "pd_ee_delta_pose",
    seed: int | None = None,
    memory=None,
    **maniskill_kwargs,
) -> EnvBase:
    """Build ManiSkill3 task ``env_id`` as a TorchRL env with batch size ``[num_envs]``.

    Args:
        env_id: any id registered with ManiSkill (built-in, ``GM-`` tasks, third-party suites).
        num_envs: parallel sub-environments. On the CPU sim each lives in its own worker process
            (a TorchRL ``ParallelEnv``; ManiSkill's CPU sim holds one scene per process); on the GPU
            sim (``sim_backend="gpu"``) they are batched inside one ManiSkill scene.
        cameras: camera rig, ``"single"``, ``"two_view"`` or ``"three_view"`` (see ``gm_rl.envs.rigs``).
        image_size: int or (height, width) of every view.
        sim_backend: ``"cpu"`` or ``"gpu"`` (ManiSkill's physx CUDA sim).
        render_backend: ``"cpu"`` (Vulkan lavapipe) or ``"gpu"``; default ``"gpu"`` iff CUDA is present.
        control_mode: ManiSkill controller; ``pd_ee_delta_pose`` by default, with the rotation sign
            corrected in ``gm_rl.envs.controller``.
        seed: seeds the first reset (and the frame-local segmentation relabelling); the same seed
            gives the same initial state.
        memory: a memory config (``gm_rl.config``) to carry the Gaussian memory as env state.
        **maniskill_kwargs: passed to the ManiSkill task (``reward_mode``, ``max_episode_steps``,
            task options such as ``num_subtasks``).

    Returns:
        a TorchRL ``EnvBase`` whose tensordicts hold the keys listed in ``ManiSkillEnv``.
    """
    lookup_env_spec(env_id)
    check_rig(cameras)
    check_image_size(image_size)
    if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    if sim_backend not in ("cpu", "gpu", "physx_cpu", "physx_cuda", "cuda"):
        raise ValueError(f"sim_backend must be 'cpu' or 'gpu', got {sim_backend!r}")
    gpu_sim = sim_backend in ("gpu", "physx_cuda", "cuda")
    if gpu_sim and not torch.cuda.is_available():
        raise RuntimeError("sim_backend='gpu' needs CUDA, and torch.cuda.is_available() is False here")
    build = functools.partial(
        ManiSkillEnv,
        env_id,
        cameras=cameras,
        image_size=image_size,
        sim_backend=sim_backend,
        render_backend=render_backend,
        control_mode=control_mode,
        **maniskill_kwargs,
    )
    if gpu_sim or num_envs == 1:
        env = build(num_envs=num_envs, seed=seed)
    else:
        env = DenseParallelEnv(num_envs, functools.partial(build, squeeze_batch=True), mp_start_method="spawn")
        env.env_id = env_id
        if seed is not None:
            env.set_seed(seed)
    return env if memory is None else with_memory(env, memory)


def with_memory(env: EnvBase, memory) -> EnvBase:
    """``env`` carrying the Gaussian memory as state: a ``StepCounter`` (the memory's clock t) and a
    ``TensorDictPrimer`` of empty ``("memory", ...)`` entries, reset per env on (partial) reset.

    ``memory`` is a ``gm_rl.config.MemoryConfig`` or a full ``Config``.
    """
    from torchrl.envs import Compose, StepCounter, TransformedEnv

    from gm_rl.config import Config, MemoryConfig
    from gm_rl.modules.gaussian_memory import memory_primer

    if isinstance(memory, MemoryConfig):
        memory = Config(memory=memory)
    if not isinstance(memory, Config):
        raise TypeError(f"memory must be a gm_rl.config.MemoryConfig or Config, got {type(memory).__name__}")
    out = TransformedEnv(env, Compose(StepCounter(), memory_primer(memory)))
    out.env_id = getattr(env, "env_id", None)
    return out


def _densify(td: TensorDictBase) -> TensorDictBase:
    """Replace, in place, lazily stacked sub-tensordicts of ``td`` by dense ones (recursively)."""
    for key in list(td.keys()):
        value = td.get(key)
        if isinstance(value, LazyStackedTensorDict):
            td.set(key, value.contiguous())
        elif isinstance(value, TensorDictBase):
            _densify(value)
    return td


class DenseParallelEnv(ParallelEnv):
    """``ParallelEnv`` whose outputs keep nested sub-tensordicts dense.

    torchrl 0.15 merges the workers' non-tensor entries (here ``("task","instruction")``) into the
    step output as a lazy stack, which turns the enclosing ``"task"`` sub-tensordict into a
    ``LazyStackedTensorDict`` in steps but not in resets; ``step_mdp`` then fails with
    "'TensorDict' object has no attribute 'stack_dim'". Densifying after each call keeps the
    structure the same in both.
    """

    def _step(self, tensordict):
        return _densify(super()._step(tensordict))

    def _reset(self, tensordict, **kwargs):
        return _densify(super()._reset(tensordict, **kwargs))

    def step_and_maybe_reset(self, tensordict):
        tensordict, tensordict_ = super().step_and_maybe_reset(tensordict)
        return _densify(tensordict), _densify(tensordict_)
