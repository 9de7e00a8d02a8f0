"""Shared scaffolding of the GM- tasks: a Panda at a table, a front camera, and a sub-task sequence.

A GM task is an ordinary ManiSkill task file (``_load_scene``, ``_initialize_episode``,
``evaluate``, rewards) whose episode is a sequence of sub-tasks. This base class keeps the
bookkeeping that ``gm_rl.envs.ManiSkillEnv`` reads:

- ``gm_task_state(info)`` -> instruction of the current sub-task, its index, the completion event
  of this step, and the number of sub-tasks (DESIGN section 4 ``("task", ...)`` keys);
- ``gm_privileged_state()`` -> task-specific ground truth for experts, losses and metrics
  (written under ``("privileged", ...)``; policies never read it).

Subclasses implement, per the ManiSkill layout:

- ``_load_scene(options)``: build actors (call ``self._load_table()`` first);
- ``_initialize_episode(env_idx, options)``: place actors, then ``self._start_episode(env_idx, plans)``
  with one list of ``SubTask`` per env;
- ``_subtask_status() -> (done [n] bool, fail [n] bool, progress [n] in [0,1])`` for each env's
  *current* sub-task (it is called once per step, in ``evaluate``);
- ``_on_subtask_completed(env_idx)`` (optional): scene events between sub-tasks (e.g. lids close);
- ``gm_privileged_state()`` (extend with task ground truth).

Sub-task bookkeeping is done in plain Python per env: the CPU sim has one env per process, and
sequences differ per env, so nothing here is worth vectorising.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.scene_builder.table import TableSceneBuilder

FRONT_EYE = (0.35, 0.0, 0.55)
FRONT_TARGET = (-0.05, 0.0, 0.05)


@dataclass
class SubTask:
    """One step of an episode's plan.

    ``kind`` names the skill (``"pick_place"``, ``"push"``, ``"stack"``, ``"touch_lid"``, ...);
    ``instruction`` is the language the policy sees; ``args`` holds task-specific targets (actor
    indices, goal positions) that the task's status function and expert read.
    """

    kind: str
    instruction: str
    args: dict = field(default_factory=dict)


class GMTaskEnv(BaseEnv):
    """Base of the GM- tasks (Panda, ManiSkill table scene, one front camera, sub-task plans)."""

    SUPPORTED_ROBOTS = ["panda"]
    SUPPORTED_REWARD_MODES = ["normalized_dense", "dense", "sparse", "none"]
    agent: Panda
    gm_background_actors = ("ground", "table-workspace")
    # Bumped whenever a change alters what an episode of a given seed asks for or records (layout,
    # plan, targets); datasets store it, so a resumed collection cannot mix two revisions.
    revision = 1
    # {colour name: (r, g, b)} the task paints its cubes in, as its instructions name them
    # (target_head.named_colour: the label of the pointer's memory cue colour); empty: none named
    cube_colours: dict = {}

    def __init__(self, *args, robot_uids="panda", robot_init_qpos_noise=0.02, **kwargs):
        self.robot_init_qpos_noise = robot_init_qpos_noise
        self.plans: list[list[SubTask]] = []
        self.subtask_index = np.zeros(0, dtype=np.int64)
        self._event = np.zeros(0, dtype=bool)
        self._failed = np.zeros(0, dtype=bool)
        self._evaluated_at = None
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ scene
    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=FRONT_EYE, target=FRONT_TARGET)
        return [CameraConfig("base_camera", pose, 128, 128, np.pi / 2, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.6, 0.7, 0.6], target=[0.0, 0.0, 0.1])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_table(self):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()

    # ------------------------------------------------------------------ sub-task bookkeeping
    def _start_episode(self, env_idx: torch.Tensor, plans: list[list[SubTask]]) -> None:
        """Install new plans for the envs in ``env_idx`` (called from ``_initialize_episode``)."""
        n = self.num_envs
        if len(self.plans) != n:
            self.plans = [[] for _ in range(n)]
            self.subtask_index = np.zeros(n, dtype=np.int64)
            self._event = np.zeros(n, dtype=bool)
            self._failed = np.zeros(n, dtype=bool)
        for i, plan in zip(env_idx.tolist(), plans):
            if not plan:
                raise ValueError("a GM task episode needs at least one sub-task")
            self.plans[i] = plan
            self.subtask_index[i] = 0
            self._event[i] = False
            self._failed[i] = False
        self._evaluated_at = None

    def current_subtask(self, i: int) -> SubTask:
        """Env ``i``'s current sub-task (its last one once the episode is complete)."""
        plan = self.plans[i]
        return plan[min(int(self.subtask_index[i]), len(plan) - 1)]

    def num_subtasks(self) -> np.ndarray:
        return np.array([len(p) for p in self.plans], dtype=np.int64)

    def is_complete(self) -> np.ndarray:
        return self.subtask_index >= self.num_subtasks()

    def _subtask_status(self):
        raise NotImplementedError

    def _on_subtask_completed(self, env_idx: list[int]) -> None:
        """Scene events after sub-tasks complete (default: none)."""

    def evaluate(self) -> dict:
        step = int(torch.as_tensor(self.elapsed_steps).max())
        if self._evaluated_at != step and len(self.plans) == self.num_envs:
            # ManiSkill calls evaluate once per step (and once at reset); advancing is guarded so a
            # second call in the same step cannot skip a sub-task.
            self._evaluated_at = step
            done, fail, self._progress = (np.asarray(x.cpu() if torch.is_tensor(x) else x) for x in self._subtask_status())
            active = ~self.is_complete() & ~self._failed
            self._event = done.astype(bool) & active
            self._failed |= fail.astype(bool) & active
            completed = np.nonzero(self._event)[0].tolist()
            self.subtask_index[completed] += 1
            if completed:
                self._on_subtask_completed(completed)
        complete = torch.as_tensor(self.is_complete(), device=self.device)
        return dict(
            success=complete,
            fail=torch.as_tensor(self._failed, device=self.device),
            subtask=torch.as_tensor(self.subtask_index, device=self.device),
        )

    def gm_task_state(self, info: dict) -> dict:
        """The ``("task", ...)`` keys: current instruction, index, completion event, count."""
        n = self.num_envs
        return dict(
            instruction=[self.current_subtask(i).instruction for i in range(n)],
            subtask=torch.as_tensor(np.minimum(self.subtask_index, self.num_subtasks() - 1)),
            subtask_done=torch.as_tensor(self._event.copy()),
            num_subtasks=torch.as_tensor(self.num_subtasks()),
        )

    def gm_privileged_state(self) -> dict:
        """Ground truth the expert needs: TCP pose, grasp state, elapsed steps. Extend in tasks."""
        return dict(
            tcp_pose=self.agent.tcp.pose.raw_pose.float(),
            gripper_width=self.agent.robot.get_qpos()[:, -2:].sum(-1, keepdim=True).float(),
            elapsed_steps=torch.as_tensor(self.elapsed_steps, device=self.device).reshape(self.num_envs, 1).long(),
        )

    # ------------------------------------------------------------------ rewards
    def compute_dense_reward(self, obs, action, info):
        """Sub-tasks completed plus the current one's progress; a failure costs one sub-task."""
        progress = torch.as_tensor(getattr(self, "_progress", np.zeros(self.num_envs)), device=self.device).float()
        done = torch.as_tensor(self.subtask_index, device=self.device).float()
        complete = torch.as_tensor(self.is_complete(), device=self.device)
        reward = done + torch.where(complete, torch.zeros_like(progress), progress)
        return reward - torch.as_tensor(self._failed, device=self.device).float()

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info) / torch.as_tensor(self.num_subtasks(), device=self.device).float()
