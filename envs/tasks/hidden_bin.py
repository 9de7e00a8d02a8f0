"""GM-HiddenBin-v1: the paper's Fig. 1 (two visually identical drawers), built from primitives.

**Task Description:**
Put the cube in the bin the instruction names (left or right), after which both bins are closed
by identical lids and look the same; do one or more pick-and-place sub-tasks with other cubes;
finally touch the lid of the bin that holds the cube. Which bin that is can only be remembered:
at the last sub-task nothing in the images or the instruction tells the two bins apart, so a
policy without memory succeeds at most half of the time.

Sub-tasks of an episode with ``num_subtasks = n`` (2 <= n <= 10; constructor kwarg ``num_subtasks``,
per reset ``options={"num_subtasks": k}``):

1. ``put_in_bin``: "put the <colour> cube in the <left|right> bin". *Left* is the bin at +y, the
   robot's left (the robot stands at x = -0.615 facing +x); in the front camera image it is on the
   right-hand side. ``LID_CLOSE_DELAY`` control steps after completion both lids are placed onto
   their bins (kinematically), hiding the cube. The delay lets the cameras see the cube resting in
   its bin: closing in the completion step (revision 2) hid it while every view still showed it in
   the gripper, so a memory never held it where it lay.
2. ``pick_place`` (sub-tasks 2 .. n-1): "put the <colour> cube on the <colour> marker", moving
   distractor cubes onto flat visual-only markers (cycling through the distractors; a cube may be
   moved again to another free marker). Distractor cubes share colours (two of three are
   identical); any cube of the named colour on the named marker completes the sub-task. Of two
   identical cubes the expert moves (and the privileged target names) the one nearer to the marker.
3. ``touch_lid`` (sub-task n): "touch the lid of the bin that holds the <colour> cube" (the same
   text whichever bin it is).

**Randomizations:**
- the bins' centres: left y in [0.15, 0.19], right y in [-0.19, -0.15], x in [0.04, 0.09] each,
  independently; the bin holding the cube (left or right, probability 1/2 each);
- the lids rest flat on the table behind their bins (+x) until they close;
- the cube's colour (from an 8-colour palette), the distractors' colours (three cubes, colours
  ``[a, a, b]`` in random order, none the cube's colour), the four markers' colours (distinct);
- the positions of all cubes and markers, rejection-sampled in front of the bins (x from -0.18 to
  5.5 cm before the nearest lid's front edge, |y| <= 0.28; any two at least 6.5 cm apart in x or 10 cm
  in y, so the Panda hand, whose long axis stays along y, never passes over a bin nor opens its
  fingers onto a neighbour), and the cubes' yaws (within +-0.25 rad);
- the order in which distractors are moved and the free markers they go to.

**Success Conditions:**
- ``put_in_bin``: the cube rests inside the named bin (centre within the inner walls, below their
  top, slower than 5 cm/s), released, with the TCP at least 4 cm above the lid height (so the lids
  can close). The cube resting released in the other bin is a failure.
- ``pick_place``: a cube of the named colour is released within 2.5 cm (in xy) of the marker's
  centre, resting on the table.
- ``touch_lid``: the TCP inside the correct lid's footprint and at most 2.5 cm above its top
  surface; the same on the other lid is a failure (the episode terminates). Neither counts before
  the lids have closed; until then the privileged goal hovers ``TOUCH_WAIT_HEIGHT`` above where the
  lid will be (the target pose is the lid's own, where it rests).
The episode succeeds when the last sub-task completes.
"""
from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose
from sapien.render import RenderBodyComponent

from gm_rl.envs.tasks.base import GMTaskEnv, SubTask

PALETTE = {
    "red": (0.85, 0.10, 0.10),
    "green": (0.10, 0.65, 0.15),
    "blue": (0.10, 0.25, 0.90),
    "yellow": (0.95, 0.85, 0.10),
    "purple": (0.55, 0.15, 0.75),
    "orange": (1.00, 0.50, 0.05),
    "cyan": (0.10, 0.80, 0.85),
    "white": (0.95, 0.95, 0.95),
}
COLOUR_NAMES = tuple(PALETTE)
BIN_COLOUR = (0.45, 0.45, 0.50, 1.0)
BIN_NAMES = ("left", "right")  # index 0 = +y (the robot's left), index 1 = -y

CUBE_HALF = 0.02
BIN_INNER_HALF = 0.055  # inner half width of a bin (x and y)
BIN_WALL = 0.01  # wall thickness
BIN_OUTER_HALF = BIN_INNER_HALF + BIN_WALL
BIN_FLOOR = 0.01  # floor thickness
BIN_HEIGHT = 0.07  # top of the walls above the table
LID_HALF = 0.07  # lid half width (covers the walls)
LID_HALF_THICK = 0.005
LID_TOP = BIN_HEIGHT + 2 * LID_HALF_THICK  # top of a closed lid
LID_REST_OFFSET = 0.145  # open lid: flat on the table this far behind (+x) its bin
MARKER_RADIUS = 0.03
MARKER_HALF_THICK = 0.0005
NUM_DISTRACTORS = 3
NUM_MARKERS = 4
TOUCH_HEIGHT = 0.025  # TCP at most this far above the lid top counts as touching
LID_CLOSE_DELAY = 4  # control steps from put_in_bin's completion to the lids closing (0: revision 2)
TOUCH_WAIT_HEIGHT = 0.08  # the touch goal's height above the closed lid while the lids are still open
PLACE_TOL = 0.025
BIN_X_RANGE = (0.04, 0.09)
BIN_Y_RANGE = (0.15, 0.19)
ITEM_X_MIN, ITEM_Y_MAX = -0.18, 0.28
ITEM_BIN_CLEARANCE = 0.055  # item centre to a closed lid's front edge, in x (hand half width 3.5 cm + margin)
MIN_DX, MIN_DY = 0.065, 0.10
CUBE_YAW = 0.25  # cube yaws in [-CUBE_YAW, CUBE_YAW] (the gripper axis stays near y)

KIND_PUT_IN_BIN, KIND_PICK_PLACE, KIND_TOUCH_LID = 0, 1, 2
KIND_IDS = {"put_in_bin": KIND_PUT_IN_BIN, "pick_place": KIND_PICK_PLACE, "touch_lid": KIND_TOUCH_LID}


def _set_colour(actor, rgb, env_idx) -> None:
    """Recolour the render shapes of ``actor`` in the sub-scenes ``env_idx`` (one rgb per env)."""
    for i, c in zip(env_idx, rgb):
        body = actor._objs[i].find_component_by_type(RenderBodyComponent)
        for shape in body.render_shapes:
            for part in shape.parts:
                part.material.set_base_color([float(c[0]), float(c[1]), float(c[2]), 1.0])


def _build_bin(scene, name: str):
    """An open-topped box: a floor and four walls in one kinematic actor (origin: floor centre on the table)."""
    builder = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=list(BIN_COLOUR))
    h = BIN_HEIGHT / 2
    parts = [([0, 0, BIN_FLOOR / 2], [BIN_OUTER_HALF, BIN_OUTER_HALF, BIN_FLOOR / 2])]
    for s in (1, -1):
        parts.append(([s * (BIN_INNER_HALF + BIN_WALL / 2), 0, h], [BIN_WALL / 2, BIN_OUTER_HALF, h]))
        parts.append(([0, s * (BIN_INNER_HALF + BIN_WALL / 2), h], [BIN_INNER_HALF, BIN_WALL / 2, h]))
    for p, half in parts:
        builder.add_box_collision(pose=sapien.Pose(p=p), half_size=half)
        builder.add_box_visual(pose=sapien.Pose(p=p), half_size=half, material=mat)
    builder.initial_pose = sapien.Pose(p=[0, 0, 0])
    return builder.build_kinematic(name=name)


def _build_marker(scene, name: str):
    """A thin flat disc, visual only (no collision), kinematic."""
    builder = scene.create_actor_builder()
    builder.add_cylinder_visual(
        pose=sapien.Pose(q=[np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0]),  # cylinder axis x -> z
        radius=MARKER_RADIUS,
        half_length=MARKER_HALF_THICK,
        material=sapien.render.RenderMaterial(base_color=[1, 1, 1, 1]),
    )
    builder.initial_pose = sapien.Pose(p=[0, 0, MARKER_HALF_THICK])
    return builder.build_kinematic(name=name)


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], -1)


@register_env("GM-HiddenBin-v1", max_episode_steps=600)
class HiddenBinEnv(GMTaskEnv):
    # 3: the lids close LID_CLOSE_DELAY steps after put_in_bin (2: in the same step);
    # 2: pick_place targets the twin nearer to the marker (1: an arbitrary one)
    revision = 3
    cube_colours = PALETTE

    def __init__(self, *args, num_subtasks: int = 3, **kwargs):
        self.default_num_subtasks = self._check_num_subtasks(num_subtasks)
        super().__init__(*args, **kwargs)

    @staticmethod
    def _check_num_subtasks(k) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 2 <= int(k) <= 10:
            raise ValueError(f"GM-HiddenBin-v1: num_subtasks must be an int in [2, 10], got {k!r}")
        return int(k)

    # ------------------------------------------------------------------ scene
    def _load_scene(self, options: dict):
        self._load_table()
        self.bins = [_build_bin(self.scene, f"bin_{n}") for n in BIN_NAMES]
        self.lids = [
            actors.build_box(
                self.scene, [LID_HALF, LID_HALF, LID_HALF_THICK], list(BIN_COLOUR), f"lid_{n}", body_type="kinematic",
                initial_pose=sapien.Pose(p=[0.3, 0, LID_HALF_THICK]),
            )
            for n in BIN_NAMES
        ]
        self.cube = actors.build_cube(
            self.scene, CUBE_HALF, [1, 0, 0, 1], "cube", initial_pose=sapien.Pose(p=[0, 0, CUBE_HALF])
        )
        self.distractors = [
            actors.build_cube(
                self.scene, CUBE_HALF, [1, 1, 1, 1], f"distractor_{k}",
                initial_pose=sapien.Pose(p=[-0.1, 0.1 * k, CUBE_HALF]),
            )
            for k in range(NUM_DISTRACTORS)
        ]
        self.markers = [_build_marker(self.scene, f"marker_{k}") for k in range(NUM_MARKERS)]
        self.cubes = [self.cube] + self.distractors  # cube index 0 = the hidden cube

    # ------------------------------------------------------------------ episode
    def _sample_layout(self, rng: np.random.RandomState):
        """Bin centres [2,2] and positions [1 + D + M, 2] of cubes then markers.

        Cubes and markers lie in front of the bins (towards the robot), far enough that the Panda
        hand (+-3.5 cm across its axis, +-10 cm along it, its axis kept along y) never passes over a
        bin, and spaced so that open fingers (+-6.8 cm along y) never reach a neighbour: two items
        are at least ``MIN_DX`` apart in x or ``MIN_DY`` apart in y.
        """
        count = 1 + NUM_DISTRACTORS + NUM_MARKERS
        for _ in range(200):
            bins = np.array(
                [
                    [rng.uniform(*BIN_X_RANGE), rng.uniform(*BIN_Y_RANGE)],
                    [rng.uniform(*BIN_X_RANGE), -rng.uniform(*BIN_Y_RANGE)],
                ]
            )
            x_max = bins[:, 0].min() - LID_HALF - ITEM_BIN_CLEARANCE
            points = []
            for _ in range(400):
                p = np.array([rng.uniform(ITEM_X_MIN, x_max), rng.uniform(-ITEM_Y_MAX, ITEM_Y_MAX)])
                if any(abs(p[0] - q[0]) < MIN_DX and abs(p[1] - q[1]) < MIN_DY for q in points):
                    continue
                points.append(p)
                if len(points) == count:
                    return bins, np.array(points)
        raise RuntimeError("GM-HiddenBin-v1: could not sample a layout")

    def _plan(self, rng: np.random.RandomState, n_sub: int, points: np.ndarray):
        """Colours, bin choice and the sub-task list of one env.

        ``points``: [1 + D + M, 2] the layout's cube then marker positions (``_sample_layout``).
        """
        marker_xy = points[1 + NUM_DISTRACTORS :]
        names = list(COLOUR_NAMES)
        cube_c = names[rng.randint(len(names))]
        rest = [c for c in names if c != cube_c]
        a, b = rng.choice(len(rest), 2, replace=False)
        distractor_c = [rest[a], rest[a], rest[b]]
        rng.shuffle(distractor_c)
        marker_c = [names[i] for i in rng.choice(len(names), NUM_MARKERS, replace=False)]
        target_bin = int(rng.randint(2))

        plan = [
            SubTask(
                "put_in_bin",
                f"put the {cube_c} cube in the {BIN_NAMES[target_bin]} bin",
                dict(obj=0, bin=target_bin),
            )
        ]
        on_marker = {}  # distractor k -> marker index it rests on
        xy = {k: points[1 + k] for k in range(NUM_DISTRACTORS)}  # planned distractor positions
        order = list(rng.permutation(NUM_DISTRACTORS))
        for s in range(n_sub - 2):
            k = int(order[s % NUM_DISTRACTORS])
            occupied = set(on_marker.values())
            free = [m for m in range(NUM_MARKERS) if m not in occupied]
            m = int(free[rng.randint(len(free))])
            twins = [j for j in range(NUM_DISTRACTORS) if distractor_c[j] == distractor_c[k]]
            # Any cube of the named colour completes the sub-task, but the expert (and the
            # privileged target a policy learns to point at) must commit to one that the images
            # identify: of two identical cubes, the one nearer to the marker. An arbitrary pick
            # would teach a regressor the midpoint of the two.
            k = min(twins, key=lambda j: float(np.linalg.norm(xy[j] - marker_xy[m])))
            on_marker[k] = m
            xy[k] = marker_xy[m]
            plan.append(
                SubTask(
                    "pick_place",
                    f"put the {distractor_c[k]} cube on the {marker_c[m]} marker",
                    dict(obj=1 + k, candidates=[1 + j for j in twins], marker=m),
                )
            )
        plan.append(
            SubTask("touch_lid", f"touch the lid of the bin that holds the {cube_c} cube", dict(bin=target_bin))
        )
        colours = dict(cube=cube_c, distractors=distractor_c, markers=marker_c)
        return plan, colours, target_bin

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        n_sub = self._check_num_subtasks(options.get("num_subtasks", self.default_num_subtasks))
        idx = env_idx.cpu().tolist()
        if not hasattr(self, "bin_xy") or self.bin_xy.shape[0] != self.num_envs:
            self.bin_xy = torch.zeros(self.num_envs, 2, 2, device=self.device)
            self.marker_xy = torch.zeros(self.num_envs, NUM_MARKERS, 2, device=self.device)
            self.cube_bin = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
            self.lids_closed = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            self.lids_close_at = torch.full((self.num_envs,), -1, dtype=torch.long, device=self.device)
            self.episode_colours = [None] * self.num_envs
        self._grasp_step = None
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            plans, bins, points, yaws, colour_rows = [], [], [], [], []
            for i in idx:
                rng = self._batched_episode_rng[i]
                b, pts = self._sample_layout(rng)
                plan, colours, target_bin = self._plan(rng, n_sub, pts)
                yaws.append(rng.uniform(-CUBE_YAW, CUBE_YAW, size=1 + NUM_DISTRACTORS))
                plans.append(plan)
                bins.append(b)
                points.append(pts)
                colour_rows.append(colours)
                self.cube_bin[i] = target_bin
                self.episode_colours[i] = colours
            bins = torch.as_tensor(np.stack(bins), dtype=torch.float32)
            points = torch.as_tensor(np.stack(points), dtype=torch.float32)
            yaws = torch.as_tensor(np.stack(yaws), dtype=torch.float32)
            self.bin_xy[env_idx] = bins.to(self.device)
            self.marker_xy[env_idx] = points[:, 1 + NUM_DISTRACTORS :].to(self.device)
            self.lids_closed[env_idx] = False
            self.lids_close_at[env_idx] = -1
            b = len(idx)
            for j in range(2):
                p = torch.zeros(b, 3)
                p[:, :2] = bins[:, j]
                self.bins[j].set_pose(Pose.create_from_pq(p))
                lp = p.clone()
                lp[:, 0] += LID_REST_OFFSET
                lp[:, 2] = LID_HALF_THICK
                self.lids[j].set_pose(Pose.create_from_pq(lp))
            for k, cube in enumerate(self.cubes):
                p = torch.zeros(b, 3)
                p[:, :2] = points[:, k]
                p[:, 2] = CUBE_HALF
                cube.set_pose(Pose.create_from_pq(p, torch.as_tensor(_yaw_quat(yaws[:, k].numpy()))))
                cube.set_linear_velocity(torch.zeros(b, 3))
                cube.set_angular_velocity(torch.zeros(b, 3))
            for m, marker in enumerate(self.markers):
                p = torch.zeros(b, 3)
                p[:, :2] = points[:, 1 + NUM_DISTRACTORS + m]
                p[:, 2] = MARKER_HALF_THICK
                marker.set_pose(Pose.create_from_pq(p))
        _set_colour(self.cube, [PALETTE[c["cube"]] for c in colour_rows], idx)
        for k, d in enumerate(self.distractors):
            _set_colour(d, [PALETTE[c["distractors"][k]] for c in colour_rows], idx)
        for m, marker in enumerate(self.markers):
            _set_colour(marker, [PALETTE[c["markers"][m]] for c in colour_rows], idx)
        self._start_episode(env_idx, plans)

    # ------------------------------------------------------------------ sub-task logic
    def _cube_pos(self) -> torch.Tensor:
        """[n, C, 3] positions of all cubes (index 0 the hidden cube)."""
        return torch.stack([c.pose.p for c in self.cubes], 1)

    def _lid_pos(self) -> torch.Tensor:
        return torch.stack([lid.pose.p for lid in self.lids], 1)

    def _in_bin(self, pos: torch.Tensor) -> torch.Tensor:
        """[n, 2] whether point ``pos`` [n, 3] lies inside each bin (centre within the walls, below their top)."""
        d = (pos[:, None, :2] - self.bin_xy).abs()
        return (d < BIN_INNER_HALF).all(-1) & (pos[:, None, 2] < BIN_HEIGHT - 0.01)

    def _touching(self, tcp: torch.Tensor) -> torch.Tensor:
        """[n, 2] whether the TCP touches the top of each (closed) lid."""
        lid = self._lid_pos()
        inside = ((tcp[:, None, :2] - lid[..., :2]).abs() < LID_HALF - 0.005).all(-1)
        height = tcp[:, None, 2] - (lid[..., 2] + LID_HALF_THICK)
        return inside & (height < TOUCH_HEIGHT) & (height > -0.02) & self.lids_closed[:, None]

    def _grasped(self, i: int, k: int) -> bool:
        """The simulator's grasp flag of cube ``k`` in env ``i`` (cached per step: it is costly)."""
        step = int(torch.as_tensor(self.elapsed_steps).max())
        if getattr(self, "_grasp_step", None) != step:
            self._grasp_step, self._grasp_cache = step, {}
        if k not in self._grasp_cache:
            self._grasp_cache[k] = self.agent.is_grasping(self.cubes[k]).cpu()
        return bool(self._grasp_cache[k][i])

    def _targets(self):
        """Per env: kind [n], target object pose [n,7], goal position [n,3], grasped [n], placed [n]."""
        n = self.num_envs
        dev = self.device
        cubes = torch.stack([c.pose.raw_pose for c in self.cubes], 1)
        lids = torch.stack([lid.pose.raw_pose for lid in self.lids], 1)
        speed = torch.stack([c.linear_velocity.norm(dim=-1) for c in self.cubes], 1)
        kind = torch.zeros(n, dtype=torch.long, device=dev)
        pose = torch.zeros(n, 7, device=dev)
        goal = torch.zeros(n, 3, device=dev)
        grasped = torch.zeros(n, dtype=torch.bool, device=dev)
        placed = torch.zeros(n, dtype=torch.bool, device=dev)
        wrong = torch.zeros(n, dtype=torch.bool, device=dev)
        for i in range(n):
            st = self.current_subtask(i)
            kind[i] = KIND_IDS[st.kind]
            if st.kind == "put_in_bin":
                o, b = st.args["obj"], st.args["bin"]
                pose[i] = cubes[i, o]
                goal[i, :2] = self.bin_xy[i, b]
                goal[i, 2] = BIN_HEIGHT + CUBE_HALF + 0.012  # released just above the walls, drops in
                inside = self._in_bin(cubes[i : i + 1, o, :3])[0]
                grasped[i] = self._grasped(i, o)
                placed[i] = inside[b] & ~grasped[i]
                wrong[i] = inside[1 - b] & ~grasped[i] & (speed[i, o] < 0.05)
            elif st.kind == "pick_place":
                o, m = st.args["obj"], st.args["marker"]
                pose[i] = cubes[i, o]
                goal[i, :2] = self.marker_xy[i, m]
                goal[i, 2] = CUBE_HALF
                grasped[i] = self._grasped(i, o)
                for c in st.args["candidates"]:
                    near = (cubes[i, c, :2] - self.marker_xy[i, m]).norm() < PLACE_TOL
                    if near and cubes[i, c, 2] < CUBE_HALF + 0.01 and not self._grasped(i, c):
                        placed[i] = True
            else:
                b = st.args["bin"]
                pose[i] = lids[i, b]
                goal[i] = lids[i, b, :3] if self.lids_closed[i] else self._closed_lid_pose(i, b)[:3]
                goal[i, 2] += LID_HALF_THICK + 0.008 + (0.0 if self.lids_closed[i] else TOUCH_WAIT_HEIGHT)
        return kind, pose, goal, grasped, placed, wrong, speed

    def _subtask_status(self):
        n = self.num_envs
        kind, pose, goal, grasped, placed, wrong, speed = self._targets()
        tcp = self.agent.tcp.pose.p
        done = torch.zeros(n, dtype=torch.bool, device=self.device)
        fail = torch.zeros(n, dtype=torch.bool, device=self.device)
        progress = torch.zeros(n, device=self.device)
        touching = self._touching(tcp)
        for i in range(n):
            st = self.current_subtask(i)
            d_reach = (tcp[i] - pose[i, :3]).norm()
            d_goal = (pose[i, :3] - goal[i]).norm()
            if st.kind == "put_in_bin":
                o = st.args["obj"]
                done[i] = placed[i] & (speed[i, o] < 0.05) & (tcp[i, 2] > LID_TOP + 0.04)
                fail[i] = wrong[i]
            elif st.kind == "pick_place":
                done[i] = placed[i]
            else:
                b = st.args["bin"]
                done[i] = touching[i, b]
                fail[i] = touching[i, 1 - b]
            if st.kind == "touch_lid":
                progress[i] = 1 - torch.tanh(5 * (tcp[i] - goal[i]).norm())
            else:
                # staged: reach (1/4), grasp (1/4), carry to the goal (1/2)
                reach = 1 - torch.tanh(5 * d_reach)
                carry = 1 - torch.tanh(5 * d_goal)
                progress[i] = 1.0 if placed[i] else (0.5 + 0.5 * carry if grasped[i] else 0.25 * reach)
        return done, fail, progress.clamp(0, 1)

    def _closed_lid_pose(self, i: int, j: int) -> torch.Tensor:
        """[7] where lid ``j`` of env ``i`` lies once closed: on its bin's walls, unrotated."""
        pose = torch.tensor([0.0, 0.0, BIN_HEIGHT + LID_HALF_THICK, 1.0, 0.0, 0.0, 0.0], device=self.device)
        pose[:2] = self.bin_xy[i, j]
        return pose

    def _elapsed(self) -> torch.Tensor:
        """[n] int64 control steps elapsed in each env's episode."""
        return torch.as_tensor(self.elapsed_steps, device=self.device).reshape(-1).expand(self.num_envs).long()

    def _on_subtask_completed(self, env_idx: list[int]) -> None:
        due = [i for i in env_idx if self.subtask_index[i] == 1]  # the put_in_bin sub-task just finished
        if due:
            self.lids_close_at[due] = self._elapsed()[due] + LID_CLOSE_DELAY
            self._close_due_lids()  # a delay of 0 closes them in this step, as revision 2 did

    def _close_due_lids(self) -> None:
        """Place both lids onto their bins in the envs whose ``lids_close_at`` step has come."""
        if not hasattr(self, "lids_close_at"):
            return
        close = ((self.lids_close_at >= 0) & (self._elapsed() >= self.lids_close_at) & ~self.lids_closed).nonzero().reshape(-1)
        if len(close) == 0:
            return
        for j, lid in enumerate(self.lids):
            pose = lid.pose.raw_pose.clone()
            for i in close.tolist():
                pose[i] = self._closed_lid_pose(i, j)
            lid.set_pose(Pose.create(pose))
        self.lids_closed[close] = True

    def evaluate(self) -> dict:
        # before the sub-task status, so a touch is judged against the lids where they now lie
        self._close_due_lids()
        return super().evaluate()

    # ------------------------------------------------------------------ privileged state
    def gm_privileged_state(self) -> dict:
        state = super().gm_privileged_state()
        kind, pose, goal, grasped, placed, _, _ = self._targets()
        n = self.num_envs
        bin_pose = torch.zeros(n, 2, 7, device=self.device)
        bin_pose[..., :2] = self.bin_xy
        bin_pose[..., 3] = 1.0
        state.update(
            subtask_kind=kind.reshape(n, 1),
            target_pose=pose.float(),
            goal_pos=goal.float(),
            is_grasped=grasped.reshape(n, 1),
            target_placed=placed.reshape(n, 1),
            cube_bin=self.cube_bin.reshape(n, 1).clone(),
            bin_pose=bin_pose,
            lid_pose=torch.stack([lid.pose.raw_pose for lid in self.lids], 1).float(),
            lids_closed=self.lids_closed.reshape(n, 1).clone(),
        )
        return state


HiddenBinEnv.__doc__ = __doc__
