"""GM-PutBack-v1: 3D position memory (move cubes away to markers, then put them back).

**Task Description:**
Coloured cubes stand at random places on the table, each with a flat goal marker of its own colour
somewhere else. The Panda first moves every cube onto its marker; after intervening sub-tasks it
must put each cube back where it was, with nothing in the scene marking the original place.
Sub-tasks, in order (``num_subtasks`` = n in [2, 10], ``k = n // 2`` cubes to put back):

1. ``k`` move-away sub-tasks, one per cube in a seeded order: "put the <colour> cube on the <colour> marker";
2. if n is odd, one intervening sub-task with an extra distractor cube:
   "put the <colour> cube on the <colour> marker" (it is never put back);
3. ``k`` put-back sub-tasks, one per cube in a new seeded order: "put the <colour> cube back where it was".

So n=2: 1 cube (away, back); n=5: 2 cubes + 1 distractor; n=10: 5 cubes. For each cube, the
move-aways of the cubes after it and the put-backs before it are further intervening sub-tasks
(for n >= 3 every put-back has at least one sub-task between it and its cube's move-away).
The instruction never names a place, so the original position must come from memory.

**Randomizations:**
- the cube colours are a seeded draw of distinct colours from an 8-colour palette (red, green, blue,
  yellow, orange, purple, cyan, pink); unused palette cubes and markers are parked off the table,
  out of every view (on the floor behind the cameras);
- the original cube positions and the marker positions (2 points per cube in use) are drawn
  uniformly at random in x in [-0.2, 0.15], y in [-0.25, 0.25], within 0.77 m (xy) of the robot base,
  with at least 9 cm between any two,
  so the layout is no grid and the free places left by moved cubes say nothing about where they were;
- each cube's and each marker's yaw is random; the move-away and put-back orders are seeded permutations;
- the robot's initial joint positions get the table scene's usual small noise.

**Success Conditions:**
- a sub-task is done when its cube's centre is within 2.5 cm (3D distance) of its goal (the marker's
  centre lifted to the resting cube height, or the cube's original centre for a put-back), the cube is
  released (not grasped) and resting (linear speed <= 2 cm/s, angular speed <= 0.5 rad/s);
- the episode succeeds when all sub-tasks are done in order; a put-back farther than 2.5 cm off
  simply does not complete (the policy may correct it);
- the episode fails if a cube in use falls off the table (centre below z = -5 cm).
"""
from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from gm_rl.envs.tasks.base import GMTaskEnv, SubTask

PALETTE = (
    ("red", (0.85, 0.10, 0.10, 1.0)),
    ("green", (0.10, 0.65, 0.15, 1.0)),
    ("blue", (0.10, 0.25, 0.90, 1.0)),
    ("yellow", (0.95, 0.85, 0.10, 1.0)),
    ("orange", (1.00, 0.50, 0.00, 1.0)),
    ("purple", (0.50, 0.15, 0.70, 1.0)),
    ("cyan", (0.10, 0.80, 0.85, 1.0)),
    ("pink", (1.00, 0.55, 0.75, 1.0)),
)
KIND_IDS = {"move_away": 0, "intervene": 1, "put_back": 2}
MAX_SUBTASKS = 10
STEPS_PER_SUBTASK = 60


def subtask_layout(num_subtasks: int) -> tuple[int, bool]:
    """``num_subtasks`` -> (cubes to move away and put back, whether a distractor sub-task is added)."""
    if not 2 <= int(num_subtasks) <= MAX_SUBTASKS:
        raise ValueError(f"GM-PutBack-v1 supports num_subtasks in [2, {MAX_SUBTASKS}], got {num_subtasks!r}")
    return int(num_subtasks) // 2, bool(int(num_subtasks) % 2)


def sample_points(
    rng: np.random.RandomState, count: int, low, high, min_dist: float, center=(0.0, 0.0), max_radius=np.inf
) -> np.ndarray:
    """``count`` xy points uniform in the box [low, high] and within ``max_radius`` of ``center``,
    with pairwise distance >= ``min_dist`` (random sequential adsorption over batches of candidates)."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    for _ in range(50):
        points: list[np.ndarray] = []
        cands = rng.uniform(low, high, size=(64 * count, 2))
        cands = cands[np.linalg.norm(cands - np.asarray(center), axis=-1) <= max_radius]
        for cand in cands:
            if all(np.linalg.norm(cand - p) >= min_dist for p in points):
                points.append(cand)
                if len(points) == count:
                    return np.stack(points)
    raise RuntimeError(f"could not place {count} points {min_dist} m apart in {low}..{high}")


@register_env("GM-PutBack-v1", max_episode_steps=STEPS_PER_SUBTASK * MAX_SUBTASKS)
class PutBackEnv(GMTaskEnv):
    cube_colours = {name: rgba[:3] for name, rgba in PALETTE}
    cube_half_size = 0.02
    marker_half_sizes = (0.03, 0.03, 0.001)
    goal_thresh = 0.025
    min_spacing = 0.09
    spawn_low = (-0.2, -0.25)
    spawn_high = (0.15, 0.25)
    robot_base_xy = (-0.615, 0.0)
    max_reach = 0.77  # xy distance from the robot base (top-down grasps fail near 0.8 m)
    rest_lin_thresh = 0.02
    rest_ang_thresh = 0.5
    fall_z = -0.05
    park_x = 2.0  # behind every camera, on the floor

    def __init__(self, *args, num_subtasks: int = 4, **kwargs):
        subtask_layout(num_subtasks)
        self.default_num_subtasks = int(num_subtasks)
        super().__init__(*args, **kwargs)

    # ------------------------------------------------------------------ scene
    def _load_scene(self, options: dict):
        self._load_table()
        self.cubes, self.markers = [], []
        for i, (name, rgba) in enumerate(PALETTE):
            self.cubes.append(
                actors.build_cube(
                    self.scene, half_size=self.cube_half_size, color=rgba, name=f"{name}_cube",
                    initial_pose=sapien.Pose(p=self._park_position(i, cube=True)),
                )
            )
            self.markers.append(
                actors.build_box(
                    self.scene, half_sizes=self.marker_half_sizes, color=rgba, name=f"{name}_marker",
                    body_type="kinematic", add_collision=False,
                    initial_pose=sapien.Pose(p=self._park_position(i, cube=False)),
                )
            )
        n = self.num_envs
        self._active = torch.zeros(n, len(PALETTE), dtype=torch.bool, device=self.device)
        self._original = torch.zeros(n, len(PALETTE), 3, device=self.device)
        self._marker_pos = torch.zeros(n, len(PALETTE), 3, device=self.device)

    def _park_position(self, i: int, cube: bool) -> list[float]:
        floor = -self.table_scene.table_height
        if cube:
            return [self.park_x, -0.7 + 0.2 * i, floor + self.cube_half_size]
        return [self.park_x + 0.3, -0.7 + 0.2 * i, floor + self.marker_half_sizes[2]]

    # ------------------------------------------------------------------ episode
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        num_subtasks = int(options.get("num_subtasks", self.default_num_subtasks))
        k, distractor = subtask_layout(num_subtasks)
        used = k + int(distractor)
        P = len(PALETTE)
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            b = len(env_idx)
            parked_cubes = [self._park_position(i, True) for i in range(P)]
            parked_markers = [self._park_position(i, False) for i in range(P)]
            cube_p = torch.tensor(parked_cubes, dtype=torch.float32).expand(b, P, 3).clone()
            marker_p = torch.tensor(parked_markers, dtype=torch.float32).expand(b, P, 3).clone()
            cube_yaw = torch.zeros(b, P)
            marker_yaw = torch.zeros(b, P)
            active = torch.zeros(b, P, dtype=torch.bool)
            plans = []
            for j, i in enumerate(env_idx.tolist()):
                rng = self._batched_episode_rng[i]
                colours = rng.choice(P, size=used, replace=False)
                xy = sample_points(
                    rng, 2 * used, self.spawn_low, self.spawn_high, self.min_spacing, self.robot_base_xy, self.max_reach
                )
                yaws = rng.uniform(-np.pi, np.pi, size=(2, used))
                for u, c in enumerate(colours):
                    cube_p[j, c] = torch.tensor([xy[u, 0], xy[u, 1], self.cube_half_size])
                    marker_p[j, c] = torch.tensor([xy[used + u, 0], xy[used + u, 1], self.marker_half_sizes[2]])
                    cube_yaw[j, c], marker_yaw[j, c] = float(yaws[0, u]), float(yaws[1, u])
                    active[j, c] = True
                away = [int(c) for c in rng.permutation(colours[:k])]
                back = [int(c) for c in rng.permutation(colours[:k])]
                if k >= 2 and not distractor and back[0] == away[-1]:
                    back[0], back[1] = back[1], back[0]  # at least one sub-task between away and back
                plan = [self._marker_subtask(c, cube_p[j, c], marker_p[j, c], "move_away") for c in away]
                if distractor:
                    c = int(colours[k])
                    plan.append(self._marker_subtask(c, cube_p[j, c], marker_p[j, c], "intervene"))
                for c in back:
                    plan.append(
                        SubTask(
                            "put_back",
                            f"put the {PALETTE[c][0]} cube back where it was",
                            dict(cube=c, goal=cube_p[j, c].tolist()),
                        )
                    )
                plans.append(plan)
            for c in range(P):
                self.cubes[c].set_pose(Pose.create_from_pq(cube_p[:, c], _yaw_quat(cube_yaw[:, c])))
                self.markers[c].set_pose(Pose.create_from_pq(marker_p[:, c], _yaw_quat(marker_yaw[:, c])))
            self._active[env_idx] = active.to(self._active.device)
            original = torch.where(active.unsqueeze(-1), cube_p, torch.zeros_like(cube_p))
            self._original[env_idx] = original.to(self.device)
            self._marker_pos[env_idx] = marker_p.to(self.device)
        self._grasp_cache = None
        self._start_episode(env_idx, plans)

    def _marker_subtask(self, c: int, cube_p: torch.Tensor, marker_p: torch.Tensor, kind: str) -> SubTask:
        goal = [float(marker_p[0]), float(marker_p[1]), self.cube_half_size]
        name = PALETTE[c][0]
        return SubTask(kind, f"put the {name} cube on the {name} marker", dict(cube=c, goal=goal))

    # ------------------------------------------------------------------ state of the current sub-task
    def _current_targets(self):
        """(cube palette index [n] long, goal [n,3], kind id [n] long) of each env's current sub-task."""
        subs = [self.current_subtask(i) for i in range(self.num_envs)]
        cube = torch.tensor([s.args["cube"] for s in subs], dtype=torch.long, device=self.device)
        goal = torch.tensor([s.args["goal"] for s in subs], dtype=torch.float32, device=self.device)
        kind = torch.tensor([KIND_IDS[s.kind] for s in subs], dtype=torch.long, device=self.device)
        return cube, goal, kind

    def _gather(self, cube: torch.Tensor, per_cube) -> torch.Tensor:
        """Pick, for each env, the value of its target cube from ``per_cube(actor) -> [n, ...]``."""
        out = None
        for c in torch.unique(cube).tolist():
            value = per_cube(self.cubes[c])
            if out is None:
                out = torch.zeros_like(value)
            mask = (cube == c).reshape(-1, *([1] * (value.dim() - 1)))
            out = torch.where(mask, value, out)
        return out

    def _target_grasped(self, cube: torch.Tensor) -> torch.Tensor:
        """Grasp flag [n] of each env's target cube; cached per step and target (the contact query
        is the costliest part of a CPU step; evaluate and the privileged state both need it)."""
        key = (int(torch.as_tensor(self.elapsed_steps).max()), tuple(cube.tolist()))
        cached = getattr(self, "_grasp_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        grasped = self._gather(cube, lambda a: self.agent.is_grasping(a).bool())
        self._grasp_cache = (key, grasped)
        return grasped

    def _subtask_status(self):
        cube, goal, _ = self._current_targets()
        pose = self._gather(cube, lambda a: a.pose.raw_pose)
        resting = self._gather(cube, lambda a: a.is_static(self.rest_lin_thresh, self.rest_ang_thresh).bool())
        grasped = self._target_grasped(cube)
        dist = torch.linalg.norm(pose[:, :3] - goal, dim=-1)
        placed = dist <= self.goal_thresh
        done = placed & ~grasped & resting
        cube_z = torch.stack([a.pose.p[:, 2] for a in self.cubes], 1)
        fail = ((cube_z < self.fall_z) & self._active).any(-1)
        tcp_dist = torch.linalg.norm(self.agent.tcp.pose.p - pose[:, :3], dim=-1)
        reach = torch.where(grasped | placed, torch.ones_like(tcp_dist), 1 - torch.tanh(5 * tcp_dist))
        progress = 0.25 * reach + 0.25 * (grasped | placed).float() + 0.5 * (1 - torch.tanh(5 * dist))
        return done.cpu(), fail.cpu(), progress.clamp(0, 1).cpu()

    def gm_privileged_state(self) -> dict:
        """Adds, for the current sub-task: ``target_pose`` [n,7] (the cube to move), ``goal_pos`` [n,3]
        (marker centre at cube height, or the original centre for a put-back), ``is_grasped`` [n,1],
        ``target_color`` [n,1] (palette index), ``subtask_kind`` [n,1] (0 move-away, 1 intervening,
        2 put-back); and per palette colour: ``original_pos`` [n,8,3] (cube centres at reset, zeros
        for colours not in use), ``marker_pos`` [n,8,3], ``cube_active`` [n,8] bool."""
        out = super().gm_privileged_state()
        cube, goal, kind = self._current_targets()
        n = self.num_envs
        out.update(
            target_pose=self._gather(cube, lambda a: a.pose.raw_pose).float(),
            goal_pos=goal,
            is_grasped=self._target_grasped(cube).reshape(n, 1),
            target_color=cube.reshape(n, 1),
            subtask_kind=kind.reshape(n, 1),
            original_pos=self._original.clone(),
            marker_pos=self._marker_pos.clone(),
            cube_active=self._active.clone(),
        )
        return out


PutBackEnv.__doc__ = __doc__


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Yaw angles [b] -> wxyz quaternions [b, 4] about +z."""
    half = yaw / 2
    return torch.stack([torch.cos(half), torch.zeros_like(half), torch.zeros_like(half), torch.sin(half)], -1)
