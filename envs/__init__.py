"""ManiSkill3 tasks as TorchRL environments (import name ``gm_rl.envs``).

Importing this package registers the project's ``GM-`` tasks with ManiSkill and, on a machine
without an NVIDIA Vulkan driver, points Vulkan at Mesa's lavapipe software renderer (SAPIEN needs
Mesa >= 24.3; README's set-up installs it) unless ``VK_ICD_FILENAMES`` is already set.
"""
import os as _os

_LAVAPIPE_ICD = "/usr/share/vulkan/icd.d/lvp_icd.json"
_NVIDIA_ICDS = ("/usr/share/vulkan/icd.d/nvidia_icd.json", "/etc/vulkan/icd.d/nvidia_icd.json")
if (
    "VK_ICD_FILENAMES" not in _os.environ
    and _os.path.exists(_LAVAPIPE_ICD)
    and not any(_os.path.exists(p) for p in _NVIDIA_ICDS)
):
    _os.environ["VK_ICD_FILENAMES"] = _LAVAPIPE_ICD

import mani_skill.envs  # noqa: E402,F401  (registers ManiSkill's built-in tasks)

from gm_rl.envs import tasks  # noqa: E402,F401  (registers the GM- tasks)
from gm_rl.envs.experts import make_expert  # noqa: E402
from gm_rl.envs.make import make_env  # noqa: E402
from gm_rl.envs.maniskill_env import ManiSkillEnv  # noqa: E402
from gm_rl.envs.rigs import RIGS  # noqa: E402

__all__ = ["make_env", "make_expert", "ManiSkillEnv", "RIGS"]
