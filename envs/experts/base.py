"""The scripted-expert policy interface and its registry."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

EXPERTS: dict[str, type] = {}
"""env id -> ScriptedExpert subclass."""


def register_expert(*env_ids: str):
    """Class decorator: make ``cls`` the expert of ``env_ids``."""

    def wrap(cls):
        for env_id in env_ids:
            EXPERTS[env_id] = cls
        return cls

    return wrap


class ScriptedExpert(TensorDictModuleBase):
    """A waypoint controller on privileged state, as a TorchRL policy writing ``"action"`` [..., 7].

    Subclasses set ``in_keys`` and implement ``act(td) -> action`` on a tensordict flattened to one
    batch dim [B]; ``forward`` handles any batch shape (``[]`` for a single CPU env, ``[B]`` batched).
    """

    in_keys: list = []
    out_keys = ["action"]
    revision = 1  # bumped when the expert's trajectories change (recorded by datasets, like the task's)

    def act(self, td: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat = tensordict.reshape(-1) if tensordict.batch_dims != 1 else tensordict
        action = self.act(flat).clamp(-1.0, 1.0)
        return tensordict.set("action", action.reshape(*tensordict.batch_size, action.shape[-1]))


def make_expert(env) -> ScriptedExpert:
    """The scripted expert of ``env``'s task (a GM- env built by ``make_env``)."""
    env_id = getattr(env, "env_id", None) or getattr(getattr(env, "base_env", None), "env_id", None)
    if env_id not in EXPERTS:
        raise KeyError(f"no scripted expert for env id {env_id!r}; experts exist for {sorted(EXPERTS)}")
    return EXPERTS[env_id]()
