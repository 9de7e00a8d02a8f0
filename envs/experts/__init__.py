"""Scripted experts of the GM- tasks as TorchRL policies (``make_expert``).

An expert reads only the env's tensordict (``("privileged", ...)``, ``("obs","proprio")`` and
``("task", ...)``), never the simulator object, so it runs in the main process of a collector
whose envs live in worker processes.
"""
from __future__ import annotations

from gm_rl.envs.experts.base import EXPERTS, ScriptedExpert, make_expert, register_expert

__all__ = ["EXPERTS", "ScriptedExpert", "make_expert", "register_expert"]

from gm_rl.envs.experts import hidden_bin, put_back, sequence  # noqa: E402,F401  (register experts)
