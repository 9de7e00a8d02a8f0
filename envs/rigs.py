"""Camera rigs: the views a policy sees, added to any ManiSkill task without editing its file.

The paper (section "Implementation", multi-view adaptation) renders two virtual viewpoints beside
the task's own third-person camera: a *lateral* one (azimuth +30 degrees about the vertical axis
through the point the front camera looks at) and an *overhead* one (elevation +30 degrees). We do
the same for every task: the front camera is the task's first world-fixed camera, and the added
views orbit its look-at target.

A rig is applied by subclassing the task class and overriding ``_default_sensor_configs`` (ManiSkill's
``sensor_configs=`` kwarg can only edit cameras that already exist, see DESIGN section 6).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

RIGS: dict[str, tuple[str, ...]] = {
    "none": (),  # no rendering: proprio, task and privileged keys only (experts, state-based work)
    "single": ("front",),
    "two_view": ("front", "lateral"),
    "three_view": ("front", "lateral", "overhead"),
}
"""Rig name -> the roles of its views, in the fixed order they are stacked on dim V."""

ORBIT_DEG = 30.0
MAX_ELEVATION_DEG = 85.0  # look_at with up=+z degenerates at 90 degrees

# Used when a task defines no world-fixed camera: ManiSkill's usual tabletop viewpoint.
DEFAULT_FRONT_EYE = (0.3, 0.0, 0.6)
DEFAULT_FRONT_TARGET = (-0.1, 0.0, 0.1)
DEFAULT_FOV = math.pi / 2


def check_rig(cameras: str) -> tuple[str, ...]:
    """Return the view roles of rig ``cameras``; raise a ValueError naming the known rigs."""
    if cameras not in RIGS:
        raise ValueError(f"unknown camera rig {cameras!r}; expected one of {sorted(RIGS)}")
    return RIGS[cameras]


def check_image_size(image_size) -> tuple[int, int]:
    """Normalise ``image_size`` (int or (height, width)) to (height, width) of positive ints."""
    if isinstance(image_size, (int, np.integer)):
        hw = (image_size, image_size)
    elif isinstance(image_size, (tuple, list)):
        hw = tuple(image_size)
    else:
        hw = ()
    if len(hw) != 2 or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) for s in hw):
        raise ValueError(f"image_size must be a positive int or a (height, width) pair of ints, got {image_size!r}")
    if min(hw) <= 0:
        raise ValueError(f"image_size must be > 0, got {image_size!r}")
    return int(hw[0]), int(hw[1])


@dataclass(frozen=True)
class Orbit:
    """A camera placed on a sphere around ``target``: angles in radians, radius in metres."""

    target: np.ndarray  # [3] world frame
    radius: float
    azimuth: float  # about +z, measured from +x
    elevation: float  # above the horizontal plane through target

    @property
    def eye(self) -> np.ndarray:
        ce = math.cos(self.elevation)
        offset = np.array(
            [ce * math.cos(self.azimuth), ce * math.sin(self.azimuth), math.sin(self.elevation)]
        )
        return self.target + self.radius * offset


def orbit_of(eye: np.ndarray, forward: np.ndarray, table_z: float = 0.0) -> Orbit:
    """The orbit of a camera at ``eye`` looking along ``forward`` (world frame, [3] each).

    The target is where the optical axis meets the table plane ``z = table_z``; a camera that does
    not look down gets a target one metre ahead.
    """
    forward = forward / np.linalg.norm(forward)
    if forward[2] < -1e-3 and eye[2] > table_z:
        target = eye + forward * (table_z - eye[2]) / forward[2]
    else:
        target = eye + forward
    offset = eye - target
    radius = float(np.linalg.norm(offset))
    azimuth = math.atan2(offset[1], offset[0])
    elevation = math.asin(float(np.clip(offset[2] / radius, -1.0, 1.0)))
    return Orbit(target=target, radius=radius, azimuth=azimuth, elevation=elevation)


def view_orbit(front: Orbit, role: str) -> Orbit:
    """The orbit of view ``role`` of a rig whose front camera sits on ``front``."""
    if role == "front":
        return front
    if role == "lateral":
        return replace(front, azimuth=front.azimuth + math.radians(ORBIT_DEG))
    if role == "overhead":
        elevation = min(front.elevation + math.radians(ORBIT_DEG), math.radians(MAX_ELEVATION_DEG))
        return replace(front, elevation=elevation)
    raise ValueError(f"unknown view role {role!r}; expected 'front', 'lateral' or 'overhead'")


def _front_camera(configs):
    """The task's first world-fixed camera config, or None."""
    from mani_skill.sensors.camera import CameraConfig

    if configs is None:
        return None
    if not isinstance(configs, (list, tuple)):
        configs = [configs]
    for cfg in configs:
        if isinstance(cfg, CameraConfig) and cfg.mount is None and cfg.entity_uid is None:
            return cfg
    return None


def rig_camera_configs(task_configs, cameras: str, image_size) -> list:
    """ManiSkill ``CameraConfig``s of rig ``cameras`` built around a task's default sensor configs.

    The front view keeps the task camera's uid, pose, fov and clipping planes (only its resolution
    changes); the added views are named after their role (``"lateral"``, ``"overhead"``).
    """
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils

    roles = check_rig(cameras)
    if not roles:
        return []
    height, width = check_image_size(image_size)
    base = _front_camera(task_configs)
    if base is None:
        pose = sapien_utils.look_at(DEFAULT_FRONT_EYE, DEFAULT_FRONT_TARGET)
        base = CameraConfig("front", pose=pose, width=width, height=height, fov=DEFAULT_FOV)
    if base.fov is None:
        # Intrinsics given in pixels: rescale them to the new resolution.
        intrinsic = np.asarray(base.intrinsic, dtype=np.float64).copy()
        intrinsic[0] *= width / base.width
        intrinsic[1] *= height / base.height
        front_cfg = replace(base, width=width, height=height, intrinsic=intrinsic)
    else:
        front_cfg = replace(base, width=width, height=height)

    rot = base.pose.to_transformation_matrix()
    rot = rot[0] if rot.ndim == 3 else rot
    rot = rot.detach().cpu().numpy() if isinstance(rot, torch.Tensor) else np.asarray(rot)
    eye, forward = rot[:3, 3], rot[:3, 0]  # SAPIEN camera frame: x forward, y left, z up
    front = orbit_of(eye, forward)

    configs = []
    for role in roles:
        if role == "front":
            configs.append(front_cfg)
            continue
        orbit = view_orbit(front, role)
        pose = sapien_utils.look_at(orbit.eye.tolist(), orbit.target.tolist())
        configs.append(replace(front_cfg, uid=role, pose=pose))
    return configs


_RIGGED_CLASSES: dict = {}


def rigged_task_class(task_cls: type, cameras: str, image_size) -> type:
    """A subclass of ManiSkill task ``task_cls`` whose sensors are rig ``cameras`` at ``image_size``.

    Cached per (class, rig, size) so repeated envs share one class (and pickle by reference
    through ``make_env``'s arguments, not through the class itself).
    """
    hw = check_image_size(image_size)
    check_rig(cameras)
    key = (task_cls, cameras, hw)
    if key in _RIGGED_CLASSES:
        return _RIGGED_CLASSES[key]

    def _default_sensor_configs(self):
        task_configs = super(rigged, self)._default_sensor_configs
        return rig_camera_configs(task_configs, cameras, hw)

    rigged = type(
        f"{task_cls.__name__}_{cameras}_{hw[0]}x{hw[1]}",
        (task_cls,),
        {
            "_default_sensor_configs": property(_default_sensor_configs),
            "__module__": task_cls.__module__,
            "gm_rig": cameras,
        },
    )
    _RIGGED_CLASSES[key] = rigged
    return rigged


def rig_camera_uids(env) -> tuple[str, ...]:
    """The sensor uids of a rigged ManiSkill env, in rig order."""
    if not getattr(type(env), "gm_rig", None) or not RIGS[type(env).gm_rig]:
        return ()
    configs = type(env)._default_sensor_configs.fget(env)
    return tuple(cfg.uid for cfg in configs)
