"""A ManiSkill3 task as a TorchRL ``EnvBase`` with the observation keys of DESIGN section 4.

One ``ManiSkillEnv`` owns one ManiSkill env (``num_envs`` sub-scenes: 1 on the CPU sim, any number
on the GPU sim). Specs are declared up front from a probe reset at construction. Every tensor has
the batch dims ``[num_envs]``, except in ``squeeze_batch`` mode (one CPU env with batch ``[]``),
which is how ``make_env`` builds the workers of a CPU ``ParallelEnv``.

Keys written (B = batch dims, V views in rig order, K task objects):

- ``("obs","rgb")`` uint8 [B,V,H,W,3]; ``("obs","depth")`` float32 metres [B,V,H,W], 0 = no hit;
  ``("obs","segmentation")`` int64 [B,V,H,W], frame-local (see ``observations.py``);
  ``("obs","intrinsics")`` [B,V,3,3]; ``("obs","cam2world")`` [B,V,4,4] OpenCV camera frame;
  ``("obs","proprio")`` [B,P]: robot qpos, qvel, then TCP pose (p, wxyz quaternion).
- ``("task","instruction")`` str per env; ``("task","subtask")``, ``("task","num_subtasks")`` int64
  [B,1]; ``("task","subtask_done")`` bool [B,1].
- ``("privileged","object_pose")`` [B,K,7]; ``("privileged","object_id")`` int64 [B,K] (per-scene
  segmentation ids); ``("privileged","segmentation")`` int64 [B,V,H,W] (0 background, -1 robot,
  k = index+1 into ``object_pose``).
- ``success`` bool [B,1], ``reward`` float32 [B,1], ``done``/``terminated``/``truncated`` bool [B,1].

Tasks may define ``gm_task_state(info) -> dict`` (keys ``instruction`` list[str], ``subtask``,
``subtask_done``, ``num_subtasks`` tensors [n]) to fill the ``task`` keys; other tasks get one
sub-task whose completion event is the first step of success. Tasks may also define
``gm_privileged_state() -> dict[str, Tensor [n, ...]]``, merged under ``("privileged", ...)``
(see ``gm_rl.envs.tasks.base.GMTaskEnv``).
"""
from __future__ import annotations

import contextlib
import difflib
import re

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from gm_rl.envs.controller import to_controller_action
from gm_rl.envs.observations import (
    build_id_lut,
    cam2world_from_extrinsic,
    depth_to_metres,
    frame_local_segmentation,
    privileged_segmentation,
)
from gm_rl.envs.rigs import check_image_size, check_rig, rig_camera_uids, rigged_task_class

OBS_MODE = "rgb+depth+segmentation"
BACKGROUND_ACTOR_NAMES = ("ground", "table-workspace", "table")
"""Scene furniture that segmentation reports as background (0). Tasks may extend it with a
``gm_background_actors`` attribute."""


def lookup_env_spec(env_id: str):
    """The ManiSkill registry entry of ``env_id``; a KeyError naming close matches otherwise."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    if not isinstance(env_id, str) or env_id not in REGISTERED_ENVS:
        close = difflib.get_close_matches(str(env_id), list(REGISTERED_ENVS), n=5)
        hint = f"; did you mean one of {close}?" if close else ""
        raise KeyError(
            f"unknown ManiSkill env id {env_id!r}{hint} "
            f"({len(REGISTERED_ENVS)} ids are registered; a third-party task must be registered with "
            "mani_skill.utils.registration.register_env before make_env is called)"
        )
    return REGISTERED_ENVS[env_id]


def check_assets_present(spec) -> None:
    """Refuse, with a clear error, a task whose assets are not on disk (nothing may download)."""
    from mani_skill.utils import assets

    missing = []
    for asset_id in spec.asset_download_ids or []:
        ids = (
            assets.expand_data_group_into_individual_data_source_ids(asset_id)
            if asset_id in assets.DATA_GROUPS
            else [asset_id]
        )
        missing += [i for i in ids if not assets.is_data_source_downloaded(i)]
    if missing:
        raise RuntimeError(
            f"env {spec.uid!r} needs ManiSkill assets that are not on disk: {missing[:5]}"
            f"{' ...' if len(missing) > 5 else ''}. gm-rl never downloads at run time; install them "
            "yourself (python -m mani_skill.utils.download_asset ...) on a machine with network access."
        )


def task_description(task_cls: type, env_id: str) -> str:
    """A one-sentence instruction from a ManiSkill task docstring's "Task Description" section."""
    doc = task_cls.__doc__ or ""
    match = re.search(r"\*\*Task Description:?\*\*:?\s*(.+?)(?:\n\s*\n|\*\*)", doc, re.S)
    if match:
        text = " ".join(match.group(1).split())
        return text.split(". ")[0].rstrip(".") + "."
    return f"Solve {env_id}."


@contextlib.contextmanager
def single_threaded():
    """Run torch CPU ops on one thread inside the block.

    Observation post-processing is a handful of element-wise ops on ~50k-element tensors; with two
    OpenMP threads they stall badly when the renderer's (lavapipe) threads or sibling env workers
    hold the cores (measured here: 2 ms ops taking 200 ms on a loaded 2-core machine).
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class ManiSkillEnv(EnvBase):
    """TorchRL env around one ManiSkill3 task with a camera rig. Use ``gm_rl.envs.make_env``."""

    batch_locked = True

    def __init__(
        self,
        env_id: str,
        *,
        num_envs: int = 1,
        cameras: str = "three_view",
        image_size=128,
        sim_backend: str = "cpu",
        render_backend: str | None = None,
        control_mode: str = "pd_ee_delta_pose",
        seed: int | None = None,
        squeeze_batch: bool = False,
        max_episode_steps: int | None = None,
        **maniskill_kwargs,
    ):
        spec = lookup_env_spec(env_id)
        check_rig(cameras)
        hw = check_image_size(image_size)
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        if squeeze_batch and num_envs != 1:
            raise ValueError("squeeze_batch needs num_envs == 1")
        if render_backend is None:
            render_backend = "gpu" if torch.cuda.is_available() else "cpu"
        check_assets_present(spec)
        for reserved in ("obs_mode", "sensor_configs"):
            if reserved in maniskill_kwargs:
                raise ValueError(
                    f"{reserved!r} is set by make_env (obs_mode {OBS_MODE!r}; cameras come from the rig)"
                )

        self.env_id = env_id
        self.cameras = cameras
        self.image_size = hw
        self.control_mode = control_mode
        self.num_envs = num_envs
        self._squeeze = squeeze_batch
        task_cls = rigged_task_class(spec.cls, cameras, hw)
        kwargs = dict(spec.default_kwargs)
        kwargs.update(maniskill_kwargs)
        kwargs.update(
            num_envs=num_envs,
            obs_mode=OBS_MODE if check_rig(cameras) else "state_dict",
            control_mode=control_mode,
            sim_backend=sim_backend,
            render_backend=render_backend,
        )
        self._env = task_cls(**kwargs)
        self.max_episode_steps = max_episode_steps or spec.max_episode_steps
        self.camera_uids = rig_camera_uids(self._env)
        self._instruction = task_description(spec.cls, env_id)

        super().__init__(device=self._env.device, batch_size=torch.Size([] if squeeze_batch else [num_envs]))
        self._generator = torch.Generator()
        self._pending_seed = None
        self._prev_success = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self._last_obs = None
        self._index_scene()
        if seed is not None:
            self.set_seed(seed)
        obs, info = self._env.reset(seed=seed)
        self._make_specs(self._observe(obs, info))

    # ------------------------------------------------------------------ scene bookkeeping
    def _index_scene(self):
        """Sort the scene's segmentation ids into robot links, background and task objects."""
        from mani_skill.utils.structs import Link

        env = self._env.unwrapped
        agents = getattr(env.agent, "agents", [env.agent])
        robot_names = {a.robot.name for a in agents}
        hidden = {id(o) for o in getattr(env, "_hidden_objects", [])}
        background = set(BACKGROUND_ACTOR_NAMES) | set(getattr(env, "gm_background_actors", ()))
        robot_ids, bg_ids, obj_ids, objects = [], [], [], []
        for seg_id, obj in sorted(env.segmentation_id_map.items()):
            if isinstance(obj, Link) and obj.articulation is not None and obj.articulation.name in robot_names:
                robot_ids.append(seg_id)
            elif obj.name in background or id(obj) in hidden:
                bg_ids.append(seg_id)
            else:
                obj_ids.append(seg_id)
                objects.append(obj)
        self._objects = objects
        self._object_ids = torch.tensor(obj_ids, dtype=torch.int64)
        self._lut = build_id_lut(max(env.segmentation_id_map, default=0), robot_ids, bg_ids, obj_ids)

    # ------------------------------------------------------------------ obs processing
    def _batch(self, x):
        return x[0] if self._squeeze else x

    def _stack_views(self, sensor: dict, key: str) -> torch.Tensor:
        return torch.stack([sensor[uid][key] for uid in self.camera_uids], dim=1)

    def _task_state(self, info: dict, success: torch.Tensor) -> dict:
        env = self._env.unwrapped
        if hasattr(env, "gm_task_state"):
            return env.gm_task_state(info)
        n = self.num_envs
        return dict(
            instruction=[self._instruction] * n,
            subtask=torch.zeros(n, dtype=torch.int64),
            subtask_done=success & ~self._prev_success.cpu(),
            num_subtasks=torch.ones(n, dtype=torch.int64),
        )

    def _observe(self, obs: dict, info: dict) -> TensorDict:
        """ManiSkill obs/info (leading dim num_envs) -> TensorDict with this env's batch size."""
        with single_threaded():
            return self._observe_unthreaded(obs, info)

    def _observe_unthreaded(self, obs: dict, info: dict) -> TensorDict:
        env = self._env.unwrapped
        success = torch.as_tensor(info.get("success", torch.zeros(self.num_envs, dtype=torch.bool))).cpu()
        task = self._task_state(info, success)
        # a copy: the observation's "success" views this tensor, and a later reset clears
        # _prev_success in place, which would erase the success of the step before the reset
        self._prev_success = success.to(self.device, copy=True)
        proprio = [v.reshape(self.num_envs, -1).float() for v in obs["agent"].values()]
        agent = env.agent
        if hasattr(agent, "tcp"):
            proprio.append(agent.tcp.pose.raw_pose.float())
        poses = [o.pose.raw_pose.reshape(self.num_envs, 7) for o in self._objects]
        object_pose = torch.stack(poses, 1).float() if poses else torch.zeros(self.num_envs, 0, 7)
        n = self.num_envs
        dev = self.device
        td = TensorDict(
            {
                "obs": {"proprio": torch.cat(proprio, -1)},
                "task": {
                    "subtask": task["subtask"].reshape(n, 1).to(dev),
                    "subtask_done": task["subtask_done"].reshape(n, 1).to(dev),
                    "num_subtasks": task["num_subtasks"].reshape(n, 1).to(dev),
                },
                "privileged": {
                    "object_pose": object_pose.to(dev),
                    "object_id": self._object_ids.expand(n, -1).to(dev),
                },
                "success": success.reshape(n, 1).to(dev),
            },
            batch_size=[n],
            device=dev,
        )
        if self.camera_uids:
            self._add_views(td, obs)
        if hasattr(env, "gm_privileged_state"):
            extra = {k: v.reshape(n, *v.shape[1:]).to(dev) for k, v in env.gm_privileged_state().items()}
            td.get("privileged").update(extra)
        td = self._batch(td)
        instructions = task["instruction"]
        if self._squeeze:
            td.set(("task", "instruction"), NonTensorData(instructions[0]))
        else:
            td.set(("task", "instruction"), NonTensorStack.from_list(list(instructions)))
        return td

    def _add_views(self, td: TensorDict, obs: dict) -> None:
        """Write the per-view keys (rgb, depth, segmentations, cameras) of ManiSkill ``obs`` into ``td``."""
        data, params = obs["sensor_data"], obs["sensor_param"]
        raw_seg = self._stack_views(data, "segmentation")[..., 0]
        privileged_seg = privileged_segmentation(raw_seg.cpu(), self._lut)
        dev = self.device
        td.get("obs").update(
            {
                "rgb": self._stack_views(data, "rgb"),
                "depth": depth_to_metres(self._stack_views(data, "depth")),
                "segmentation": frame_local_segmentation(privileged_seg, self._generator).to(dev),
                "intrinsics": self._stack_views(params, "intrinsic_cv").float(),
                "cam2world": cam2world_from_extrinsic(self._stack_views(params, "extrinsic_cv").float()),
            }
        )
        td.set(("privileged", "segmentation"), privileged_seg.to(dev))

    def _make_specs(self, td: TensorDict) -> None:
        batch = self.batch_size

        def spec_of(x: torch.Tensor):
            if x.dtype == torch.uint8:
                return Bounded(0, 255, shape=x.shape, dtype=torch.uint8, device=self.device)
            if x.dtype == torch.bool:
                return Categorical(2, shape=x.shape, dtype=torch.bool, device=self.device)
            return Unbounded(shape=x.shape, dtype=x.dtype, device=self.device)

        obs_spec = Composite(
            {key: spec_of(td.get(key)) for key in td.keys(True, True) if key != ("task", "instruction")},
            shape=batch,
            device=self.device,
        )
        obs_spec[("task", "instruction")] = NonTensor(shape=batch, example_data=self._instruction, device=self.device)
        self.observation_spec = obs_spec
        space = self._env.unwrapped.single_action_space
        shape = (*batch, *space.shape)
        self.action_spec = Bounded(
            torch.as_tensor(space.low).expand(shape),
            torch.as_tensor(space.high).expand(shape),
            shape=shape,
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*batch, 1), dtype=torch.float32, device=self.device)
        bool_spec = Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=bool_spec.clone(), terminated=bool_spec.clone(), truncated=bool_spec.clone(), shape=batch, device=self.device
        )

    # ------------------------------------------------------------------ EnvBase API
    def _check_action(self, action) -> torch.Tensor:
        expected = self.action_spec.shape
        if not isinstance(action, torch.Tensor):
            raise TypeError(f"'action' must be a torch.Tensor of shape {tuple(expected)}, got {type(action).__name__}")
        if not torch.is_floating_point(action):
            raise TypeError(
                f"'action' must be a floating-point tensor of shape {tuple(expected)} ({self.control_mode}, "
                f"values in [-1, 1]), got dtype {action.dtype}"
            )
        if action.shape != expected:
            raise ValueError(
                f"'action' must have shape {tuple(expected)} (batch {tuple(self.batch_size)} x "
                f"{expected[-1]} dims of {self.control_mode}), got {tuple(action.shape)}"
            )
        if not torch.isfinite(action).all():
            bad = (~torch.isfinite(action)).nonzero().tolist()
            raise ValueError(f"'action' contains NaN or inf at indices {bad[:8]}; refusing to step the simulator")
        return action.to(device=self.device, dtype=torch.float32)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._check_action(tensordict.get("action"))
        if self._squeeze:
            action = action.unsqueeze(0)
        action = to_controller_action(action, self.control_mode)
        obs, reward, terminated, _, info = self._env.step(action)
        out = self._observe(obs, info)
        n = self.num_envs
        elapsed = torch.as_tensor(self._env.unwrapped.elapsed_steps, device=self.device).reshape(n)
        truncated = (
            elapsed >= self.max_episode_steps
            if self.max_episode_steps is not None
            else torch.zeros(n, dtype=torch.bool, device=self.device)
        )
        terminated = torch.as_tensor(terminated, device=self.device).reshape(n).bool()
        out.update(
            self._batch(
                TensorDict(
                    reward=torch.as_tensor(reward, device=self.device).reshape(n, 1).float(),
                    terminated=terminated.reshape(n, 1),
                    truncated=truncated.reshape(n, 1),
                    done=(terminated | truncated).reshape(n, 1),
                    batch_size=[n],
                    device=self.device,
                )
            )
        )
        self._last_obs = out
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n).to(torch.bool)
        options = dict(kwargs.pop("options", None) or {})
        if mask is not None and not mask.any() and self._last_obs is not None:
            out = self._last_obs.exclude("reward", "done", "terminated", "truncated").clone()
        else:
            if mask is not None and not mask.all():
                options["env_idx"] = mask.nonzero().squeeze(-1).to(self.device)
                self._prev_success[mask.to(self.device)] = False
            else:
                self._prev_success.zero_()
            seed, self._pending_seed = self._pending_seed, None
            obs, info = self._env.reset(seed=seed, options=options)
            out = self._observe(obs, info)
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        self._last_obs = out
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._pending_seed = seed
        if seed is not None:
            self._generator.manual_seed(seed)

    @property
    def unwrapped(self):
        """The ManiSkill ``BaseEnv`` underneath."""
        return self._env.unwrapped

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.is_closed = True
        env = self.__dict__.get("_env")
        if env is not None:
            env.close()
