"""GM-Sequence-v1: long-horizon mixes of pick-and-place, push and stack for the BC curriculum.

**Task Description:**
A Panda arm at a table with five cubes (some of them identical in colour) must carry out a
sequence of 2 to 10 sub-tasks, one after the other, each given by a language instruction:
pick a cube up and place it on the marker, push a cube along the table onto the marker, stack
one cube on top of another, or put a cube back where it started (or back where it was first
placed). The marker of a sub-task is shown only while that sub-task is current and is taken
away once it is done, so later sub-tasks that refer to "where it started", "where you first
placed it" or "the red cube you moved before" (one of two identical red cubes) can only be
solved from memory of earlier frames.

**Randomizations:**
- the five cubes' xy positions (at least 9 cm apart, x in [-0.1, 0.15], y in [-0.25, 0.25], 0.50-0.74 m from the robot base) and
  z rotations; their colours are drawn from a palette of seven, with zero, one or two pairs of
  identical colours (identical distractors)
- the number of sub-tasks (constructor kwarg ``num_subtasks`` or reset option
  ``options={"num_subtasks": k}``, k in [1, 10]; the family is [2, 10])
- the plan: sub-task kinds, target cubes, marker positions (at least 8 cm from every cube) and
  push directions/distances (8-15 cm along a corridor free of other cubes), drawn with the
  episode's seeded RNG; every plan of 3 or more sub-tasks holds at least one memory-dependent
  sub-task at position 3 or later (``SubTask.args["needs_memory"]``)

**Success Conditions:**
- pick-and-place (and put-back): the target cube's centre is within 2.5 cm (xy) of the goal,
  resting on the table, released and static
- push: the target cube's centre is within 3 cm (xy) of the marker, on the table and static
- stack: the target cube rests on the other cube (xy within 2 cm, 4 cm above it), released, static
- the episode succeeds when every sub-task is done in order; it fails (terminates) when a cube
  falls off the table, a stack built earlier topples, or a cube other than the current target is
  moved (more than 4 cm) or lifted (the wrong one of two identical cubes, for instance)

Sub-task kind codes (``("privileged","subtask_kind")``): 0 pick-and-place (incl. put-back),
1 push, 2 stack, -1 episode complete. Twin cubes are named by something visible ("the red cube
nearer to the robot", "... on the robot's left", left = +y seen from the robot) until one of
them has been moved; after that they are named by their history ("the red cube you moved
before"), which needs memory.
"""
from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from gm_rl.envs.tasks.base import GMTaskEnv, SubTask

KIND_CODES = {"pick_place": 0, "push": 1, "stack": 2}
"""``SubTask.kind`` -> the int code written to ``("privileged","subtask_kind")`` (-1 when complete)."""

COLORS = {
    "red": (0.85, 0.1, 0.1),
    "green": (0.1, 0.7, 0.15),
    "blue": (0.1, 0.25, 0.9),
    "yellow": (0.95, 0.85, 0.1),
    "purple": (0.55, 0.15, 0.75),
    "orange": (1.0, 0.5, 0.05),
    "cyan": (0.1, 0.8, 0.85),
}
NUM_CUBES = 5
HALF = 0.02  # cube half size (m)
MARKER_RADIUS = 0.03
MARKER_COLOR = (0.95, 0.95, 0.95)
HIDDEN = (0.0, 0.0, -5.0)  # where the marker waits while no sub-task shows it (below the floor)

CUBE_REGION = ((-0.1, 0.15), (-0.25, 0.25))
GOAL_REGION = ((-0.1, 0.17), (-0.27, 0.27))
MIN_SEP = 0.08  # between cube centres at reset and between a goal and any other cube
BASE_X = -0.615
REACH = (0.50, 0.74)  # radial distance from the robot base (m); beyond ~0.78 the IK stalls at table height
PUSH_RANGE = (0.08, 0.15)
PUSH_CLEARANCE = 0.08  # other cubes vs the push corridor (incl. the pusher's approach behind the cube)
STACK_CLEARANCE = 0.14  # stacks vs the push corridor
STACK_HAND_CLEARANCE = 0.12  # stacks vs a cube to grasp or a place goal: the hand, about 20 cm long
# across its fingers, is low there (its body at the top of a stack) and knocked the top cube off

# success / fail tolerances
PLACE_TOL, PUSH_TOL, STACK_TOL = 0.025, 0.03, 0.02
MOVED_TOL, LIFT_TOL = 0.04, 0.03
MAX_SUBTASKS = 10
STEPS_PER_SUBTASK = 60

KIND_WEIGHTS = {"pick_place": 3.0, "push": 2.0, "stack": 2.0, "restore": 1.0}


# ---------------------------------------------------------------------------- planning
class _World:
    """The planner's abstract model of the table: cube xy, what each cube rests on, history."""

    def __init__(self, xy: np.ndarray, colors: list[str]):
        self.xy = xy.copy()
        self.start = xy.copy()
        self.first_place = [None] * len(xy)
        self.on = [-1] * len(xy)
        self.first_moved = [None] * len(xy)
        self.colors = colors

    def copy(self):
        w = _World(self.start, self.colors)
        w.xy = self.xy.copy()
        w.first_place = list(self.first_place)
        w.on = list(self.on)
        w.first_moved = list(self.first_moved)
        return w

    def covered(self, i):
        return any(o == i for o in self.on)

    def free(self, i):
        return not self.covered(i)

    def clear_of_stacks(self, p, radius=STACK_HAND_CLEARANCE, skip=()):
        return all(np.linalg.norm(self.xy[j] - p) >= radius for j in range(len(self.xy))
                   if j not in skip and (self.covered(j) or self.on[j] >= 0))

    def clear_of_cubes(self, p, radius, skip=()):
        return all(np.linalg.norm(self.xy[j] - p) >= radius for j in range(len(self.xy)) if j not in skip)

    def twin(self, i):
        same = [j for j in range(len(self.xy)) if j != i and self.colors[j] == self.colors[i]]
        return same[0] if same else None

    def ref(self, i):
        """(words naming cube i, whether they need memory) or None if it cannot be named now."""
        c = self.colors[i]
        j = self.twin(i)
        if j is None:
            return f"the {c} cube", False
        on_table = self.on[i] == -1 and self.on[j] == -1 and self.free(i) and self.free(j)
        mi, mj = self.first_moved[i], self.first_moved[j]
        if on_table and (mi is not None or mj is not None):
            if mj is None:
                return f"the {c} cube you moved before", True
            if mi is None:
                return f"the {c} cube you have not moved yet", True
            return (f"the {c} cube you moved first", True) if mi < mj else (f"the {c} cube you moved second", True)
        d = self.xy[i] - self.xy[j]
        if abs(d[0]) >= 0.06:
            return (f"the {c} cube nearer to the robot" if d[0] < 0 else f"the {c} cube farther from the robot"), False
        if abs(d[1]) >= 0.06:
            return (f"the {c} cube on the robot's left" if d[1] > 0 else f"the {c} cube on the robot's right"), False
        return None

    def apply(self, st: SubTask, t: int):
        a = st.args
        i = a["obj"]
        first = self.first_moved[i] is None
        if first:
            self.first_moved[i] = t
        self.on[i] = a["base"] if st.kind == "stack" else -1
        self.xy[i] = self.xy[a["base"]] if st.kind == "stack" else np.asarray(a["goal"], dtype=float)
        if first and st.kind != "stack":  # "where you first placed it" only for a first move onto the table
            self.first_place[i] = self.xy[i].copy()


def _reachable(p, margin: float = 0.0) -> bool:
    """Within the Panda's comfortable reach at table height (base at x = -0.615)."""
    return REACH[0] + margin <= float(np.hypot(p[0] - BASE_X, p[1])) <= REACH[1] - margin


def _uniform(rng, region):
    for _ in range(100):
        p = np.array([rng.uniform(*region[0]), rng.uniform(*region[1])])
        if _reachable(p):
            return p
    return p


def _in_region(p, region, margin=0.0):
    return region[0][0] + margin <= p[0] <= region[0][1] - margin and region[1][0] + margin <= p[1] <= region[1][1] - margin


def _seg_dist(p, a, b):
    ab = b - a
    s = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-9), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + s * ab)))


def _candidate(world: _World, kind: str, rng, t: int, memory_only: bool):
    """One random feasible sub-task of ``kind`` in ``world`` (or None)."""
    n = len(world.xy)
    order = rng.permutation(n)
    for i in order:
        i = int(i)
        if not world.free(i):
            continue
        ref = world.ref(i)
        if ref is None:
            continue
        words, mem = ref
        if not world.clear_of_stacks(world.xy[i], skip=(i, world.on[i])):
            continue  # the hand would come down next to a stack to grasp it
        if kind == "pick_place":
            if memory_only and not mem:
                continue
            for _ in range(30):
                g = _uniform(rng, GOAL_REGION)
                if world.clear_of_cubes(g, MIN_SEP) and world.clear_of_stacks(g, skip=(i,)):
                    return SubTask("pick_place", f"pick up {words} and place it on the marker",
                                   dict(obj=i, goal_kind="marker", goal=g, base=-1, needs_memory=mem,
                                        memory="object identity" if mem else ""))
        elif kind == "push":
            if memory_only and not mem or world.on[i] != -1:
                continue
            p = world.xy[i]
            for _ in range(30):
                ang = rng.uniform(-np.pi, np.pi)
                d = np.array([np.cos(ang), np.sin(ang)])
                g = p + d * rng.uniform(*PUSH_RANGE)
                pre = p - d * 0.07
                if not (_in_region(g, GOAL_REGION) and _reachable(g, 0.02) and _reachable(pre, 0.04)):
                    continue
                # the hand (about 20 cm wide across the push, from 6 cm above the table) sweeps over
                # lone cubes but would hit a two-cube stack: keep stacks farther from the corridor
                ok = all(_seg_dist(world.xy[j], pre, g + d * 0.03) >= (STACK_CLEARANCE if world.covered(j) or world.on[j] >= 0 else PUSH_CLEARANCE)
                         for j in range(n) if j != i)
                if ok:
                    return SubTask("push", f"push {words} along the table onto the marker",
                                   dict(obj=i, goal_kind="marker", goal=g, base=-1, needs_memory=mem,
                                        memory="object identity" if mem else ""))
        elif kind == "stack":
            for b in rng.permutation(n):
                b = int(b)
                if b == i or world.on[b] != -1 or not world.free(b) or world.on[i] == b:
                    continue
                if not world.clear_of_stacks(world.xy[b], skip=(i, b, world.on[i])):
                    continue
                bref = world.ref(b)
                if bref is None:
                    continue
                m = mem or bref[1]
                if memory_only and not m:
                    continue
                return SubTask("stack", f"stack {words} on top of {bref[0]}",
                               dict(obj=i, goal_kind="cube", goal=None, base=b, needs_memory=m,
                                    memory="object identity" if m else ""))
        elif kind == "restore":
            choices = [("start", world.start[i], "back where it started")]
            if world.first_place[i] is not None:
                choices.append(("first_place", world.first_place[i], "back where you first placed it"))
            gk, g, words_goal = choices[int(rng.randint(len(choices)))]
            if world.first_moved[i] is None or np.linalg.norm(world.xy[i] - g) < 0.06:
                continue
            if not world.clear_of_cubes(g, MIN_SEP - 0.005, skip=(i,)) or not world.clear_of_stacks(g, skip=(i, world.on[i])):
                continue
            return SubTask("pick_place", f"put {words} {words_goal}",
                           dict(obj=i, goal_kind=gk, goal=np.asarray(g).copy(), base=-1, needs_memory=True,
                                memory="start position" if gk == "start" else "first placement"))
    return None


def make_plan(rng, xy: np.ndarray, colors: list[str], k: int, tries: int = 200) -> list[SubTask]:
    """A feasible random plan of ``k`` sub-tasks (at least one memory-dependent one when k >= 3)."""
    for _ in range(tries):
        world = _World(xy, colors)
        forced = int(rng.randint(2, k)) if k >= 3 else -1
        plan = []
        for t in range(k):
            kinds = [kd for kd in KIND_WEIGHTS if kd != "restore" or t >= 1]
            w = np.array([KIND_WEIGHTS[kd] for kd in kinds])
            st = None
            for kd in rng.choice(kinds, size=len(kinds), replace=False, p=w / w.sum()):
                st = _candidate(world, str(kd), rng, t, memory_only=(t == forced))
                if st is not None:
                    break
            if st is None:
                break
            world.apply(st, t)
            plan.append(st)
        if len(plan) == k:
            return plan
    raise RuntimeError(f"could not draw a feasible plan of {k} sub-tasks")


# ---------------------------------------------------------------------------- the task
@register_env("GM-Sequence-v1", max_episode_steps=STEPS_PER_SUBTASK * MAX_SUBTASKS)
class SequenceEnv(GMTaskEnv):
    __doc__ = __doc__
    cube_colours = COLORS

    def __init__(self, *args, num_subtasks: int = 3, **kwargs):
        self.default_num_subtasks = self._check_k(num_subtasks)
        self.cube_colors: list[list[str]] = []
        super().__init__(*args, **kwargs)

    @staticmethod
    def _check_k(k):
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= int(k) <= MAX_SUBTASKS:
            raise ValueError(f"num_subtasks must be an int in [1, {MAX_SUBTASKS}], got {k!r}")
        return int(k)

    # ------------------------------------------------------------------ scene
    def _load_scene(self, options: dict):
        self._load_table()
        self.cubes = [
            actors.build_cube(self.scene, half_size=HALF, color=[*COLORS["red"], 1], name=f"cube_{k}",
                              initial_pose=sapien.Pose(p=[0.3 * k, 1.0, HALF]))
            for k in range(NUM_CUBES)
        ]
        builder = self.scene.create_actor_builder()
        builder.add_cylinder_visual(
            radius=MARKER_RADIUS, half_length=0.001,
            material=sapien.render.RenderMaterial(base_color=[*MARKER_COLOR, 1]),
            pose=sapien.Pose(q=[np.sqrt(0.5), 0, np.sqrt(0.5), 0]),  # cylinder axis x -> z
        )
        builder.initial_pose = sapien.Pose(p=HIDDEN)
        self.marker = builder.build_kinematic(name="marker")

    def _set_color(self, k: int, rgb) -> None:
        for obj in self.cubes[k]._objs:
            body = obj.find_component_by_type(sapien.render.RenderBodyComponent)
            if body is None:
                continue
            for shape in body.render_shapes:
                shape.material.set_base_color([*rgb, 1.0])

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        k = self._check_k(options.get("num_subtasks", self.default_num_subtasks))
        self._grasp_cache = None
        if len(getattr(self, "fail_reason", [])) != self.num_envs:
            self.fail_reason = [""] * self.num_envs
        for i in env_idx.tolist():
            self.fail_reason[i] = ""
        n = self.num_envs
        if len(self.cube_colors) != n:
            self.cube_colors = [["red"] * NUM_CUBES for _ in range(n)]
            self.start_xy = np.zeros((n, NUM_CUBES, 2))
            self.stacks = [[] for _ in range(n)]
            self.ref_pos = np.zeros((n, NUM_CUBES, 3))
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            b = len(env_idx)
            xyz = torch.zeros(b, NUM_CUBES, 3)
            yaw = torch.zeros(b, NUM_CUBES)
            plans = []
            for row, i in enumerate(env_idx.tolist()):
                rng = self._batched_episode_rng[i]
                xy = self._sample_layout(rng)
                pairs = int(rng.choice([0, 1, 2], p=[0.2, 0.6, 0.2]))
                names = [str(c) for c in rng.choice(list(COLORS), size=NUM_CUBES - pairs, replace=False)]
                colors = names + names[:pairs]
                colors = [colors[j] for j in rng.permutation(NUM_CUBES)]
                self.cube_colors[i] = colors
                self.start_xy[i] = xy
                self.stacks[i] = []
                xyz[row, :, :2] = torch.as_tensor(xy, dtype=torch.float32)
                yaw[row] = torch.as_tensor(rng.uniform(-np.pi, np.pi, size=NUM_CUBES), dtype=torch.float32)
                plans.append(make_plan(rng, xy, colors, k))
            xyz[..., 2] = HALF
            self._refresh_cube_bodies()
            for c in range(NUM_CUBES):
                q = torch.stack([torch.cos(yaw[:, c] / 2), torch.zeros(b), torch.zeros(b), torch.sin(yaw[:, c] / 2)], -1)
                self.cubes[c].set_pose(Pose.create_from_pq(p=xyz[:, c], q=q))
                self.cubes[c].set_linear_velocity(torch.zeros(b, 3))
                self.cubes[c].set_angular_velocity(torch.zeros(b, 3))
                if n == 1:  # per-episode colours (CPU sim: one scene per env)
                    self._set_color(c, COLORS[self.cube_colors[int(env_idx[0])][c]])
        self._start_episode(env_idx, plans)
        for i in env_idx.tolist():
            self.ref_pos[i, :, :2] = self.start_xy[i]
            self.ref_pos[i, :, 2] = HALF
        self._show_marker(env_idx.tolist())

    def _refresh_cube_bodies(self) -> None:
        """Drop the cubes' PhysX history: take each cube out of the scene and put it back.

        ``set_pose`` only teleports a body; PhysX keeps its contact pairs with the table (the pair
        never ends, the cube stays over the table), their cached manifolds and friction anchors, and
        the broadphase state from the previous episode, so the same seed used to play out
        differently depending on the episode before it (seed 210: failed at sub-task 2 when run
        first, reached sub-task 8 inside a seed loop). Removing and re-adding the body (one at a
        time, so it gets its old handle back) rebuilds those pairs from scratch, as in a fresh scene.
        CPU sim only (one scene per process); the GPU sim keeps its own buffers.
        """
        if self.gpu_sim_enabled:
            return
        for cube in self.cubes:
            for body in cube._bodies:
                body.disable()
                body.enable()

    def _sample_layout(self, rng) -> np.ndarray:
        for _ in range(1000):
            pts = []
            for _ in range(200):
                p = _uniform(rng, CUBE_REGION)
                if all(np.linalg.norm(p - q) >= MIN_SEP + 0.01 for q in pts):
                    pts.append(p)
                    if len(pts) == NUM_CUBES:
                        return np.stack(pts)
        raise RuntimeError("could not place the cubes")

    # ------------------------------------------------------------------ sub-task helpers
    def _marker_xy(self, i: int):
        st = self.current_subtask(i)
        if self.is_complete()[i] or st.args["goal_kind"] != "marker":
            return None
        return st.args["goal"]

    def _show_marker(self, env_list):
        p = self.marker.pose.p.clone()
        for i in env_list:
            g = self._marker_xy(i)
            p[i] = torch.tensor([g[0], g[1], 0.001] if g is not None else HIDDEN, dtype=p.dtype)
        self.marker.set_pose(Pose.create_from_pq(p=p, q=torch.tensor([[1.0, 0, 0, 0]]).repeat(len(p), 1)))

    def _cube_pos(self) -> torch.Tensor:
        return torch.stack([c.pose.p for c in self.cubes], 1)  # [n, K, 3]

    def _goal_pos(self, pos: torch.Tensor) -> torch.Tensor:
        """Each env's current goal for its target cube's centre [n, 3] (live for stacks)."""
        goal = torch.zeros(self.num_envs, 3, device=self.device)
        for i in range(self.num_envs):
            a = self.current_subtask(i).args
            if a["goal_kind"] == "cube":
                goal[i] = pos[i, a["base"]] + torch.tensor([0.0, 0.0, 2 * HALF], device=self.device)
            else:
                goal[i, :2] = torch.as_tensor(a["goal"], dtype=torch.float32)
                goal[i, 2] = HALF
        return goal

    def _targets(self) -> np.ndarray:
        return np.array([self.current_subtask(i).args["obj"] for i in range(self.num_envs)])

    def _grasped(self, targets: np.ndarray) -> torch.Tensor:
        """Whether each env's target cube is grasped (cached per step: contact queries cost ~2 ms)."""
        key = (int(torch.as_tensor(self.elapsed_steps).max()), tuple(targets.tolist()), tuple(self.subtask_index.tolist()))
        cached = getattr(self, "_grasp_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        out = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        for c in np.unique(targets):
            mask = torch.as_tensor(targets == c, device=self.device)
            out = torch.where(mask, self.agent.is_grasping(self.cubes[int(c)]), out)
        self._grasp_cache = (key, out)
        return out

    def _on_subtask_completed(self, env_idx: list[int]) -> None:
        pos = self._cube_pos().cpu().numpy()
        for i in env_idx:
            done = self.plans[i][self.subtask_index[i] - 1]
            obj = done.args["obj"]
            self.stacks[i] = [(top, base) for top, base in self.stacks[i] if top != obj]
            if done.kind == "stack":
                self.stacks[i].append((obj, done.args["base"]))
            self.ref_pos[i] = pos[i]
        self._show_marker(env_idx)

    # ------------------------------------------------------------------ evaluation
    def _subtask_status(self):
        n = self.num_envs
        pos = self._cube_pos()
        targets = self._targets()
        tgt = pos[torch.arange(n), torch.as_tensor(targets)]
        goal = self._goal_pos(pos)
        grasped = self._grasped(targets)
        static = torch.zeros(n, dtype=torch.bool, device=self.device)
        for c in np.unique(targets):
            mask = torch.as_tensor(targets == c, device=self.device)
            static = torch.where(mask, self.cubes[int(c)].is_static(lin_thresh=1e-2, ang_thresh=0.5), static)
        xy_err = (tgt - goal)[:, :2].norm(dim=-1)
        tcp = self.agent.tcp.pose.p
        reach = 1 - torch.tanh(5 * (tcp - tgt).norm(dim=-1))
        place = 1 - torch.tanh(5 * (tgt - goal).norm(dim=-1))
        done = np.zeros(n, dtype=bool)
        fail = np.zeros(n, dtype=bool)
        progress = np.zeros(n)
        pos_np = pos.cpu().numpy()
        for i in range(n):
            st = self.current_subtask(i)
            kind, t = st.kind, targets[i]
            if kind == "push":
                on_table = abs(float(tgt[i, 2]) - HALF) < 0.005
                done[i] = bool(xy_err[i] < PUSH_TOL) and on_table and bool(static[i])
                start = np.linalg.norm(self.ref_pos[i, t, :2] - goal[i, :2].cpu().numpy())
                progress[i] = 0.3 * float(reach[i]) + 0.7 * float(np.clip(1 - float(xy_err[i]) / max(start, 1e-6), 0, 1))
            else:
                z_ok = abs(float((tgt[i] - goal[i])[2])) < (0.006 if kind == "stack" else 0.005)
                tol = STACK_TOL if kind == "stack" else PLACE_TOL
                done[i] = bool(xy_err[i] < tol) and z_ok and not bool(grasped[i]) and bool(static[i])
                progress[i] = 0.3 * float(reach[i]) if not grasped[i] else 0.4 + 0.5 * float(place[i])
            # failures: a cube off the table, a toppled stack, a non-target cube moved or lifted
            reason = self._failure(i, pos_np[i], t)
            if reason and not self.fail_reason[i]:
                self.fail_reason[i] = reason
            fail[i] = bool(reason)
        return done, fail, progress

    def _failure(self, i: int, p: np.ndarray, target: int) -> str:
        """Why env ``i`` fails now ("" if it does not): p [K, 3] cube centres."""
        if (p[:, 2] < -0.02).any():
            return "a cube fell off the table"
        for top, base in self.stacks[i]:
            d = p[top] - p[base]
            if top != target and (np.linalg.norm(d[:2]) > 0.025 or abs(d[2] - 2 * HALF) > 0.01):
                return "a stack toppled"
        for j in range(NUM_CUBES):
            if j == target:
                continue
            if np.linalg.norm(p[j, :2] - self.ref_pos[i, j, :2]) > MOVED_TOL:
                return f"cube {j} (not the target) was moved"
            if p[j, 2] - self.ref_pos[i, j, 2] > LIFT_TOL:
                return f"cube {j} (not the target) was lifted"
        return ""

    # ------------------------------------------------------------------ privileged state
    def gm_privileged_state(self) -> dict:
        out = super().gm_privileged_state()
        n = self.num_envs
        pose = torch.stack([c.pose.raw_pose for c in self.cubes], 1).float()  # [n, K, 7]
        targets = self._targets()
        complete = self.is_complete() if len(self.plans) == n else np.ones(n, dtype=bool)
        kind = torch.tensor([-1 if complete[i] else KIND_CODES[self.current_subtask(i).kind] for i in range(n)])
        base = torch.tensor([self.current_subtask(i).args["base"] for i in range(n)])
        memory = torch.tensor([bool(self.current_subtask(i).args["needs_memory"]) for i in range(n)])
        out.update(
            subtask_kind=kind.reshape(n, 1).to(self.device),
            subtask_needs_memory=memory.reshape(n, 1).to(self.device),
            target_index=torch.as_tensor(targets).reshape(n, 1).long().to(self.device),
            base_index=base.reshape(n, 1).to(self.device),
            target_pose=pose[torch.arange(n), torch.as_tensor(targets)],
            goal_pos=self._goal_pos(pose[..., :3]),
            is_grasped=self._grasped(targets).reshape(n, 1),
            cube_pose=pose,
            cube_start_pos=torch.cat(
                [torch.as_tensor(self.start_xy, dtype=torch.float32), torch.full((n, NUM_CUBES, 1), HALF)], -1
            ).to(self.device),
            marker_pose=self.marker.pose.raw_pose.float(),
        )
        return out
