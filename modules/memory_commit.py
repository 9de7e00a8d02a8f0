"""``MemoryCommit``: whether this step's memory write lands (paper: "a binary signal triggering the
UMA update").

``GaussianMemory`` computes the written memory every step (UMA runs anyway for the read stream);
this module, placed after the completion head, keeps it where a write is due and the old memory
elsewhere: every ``write_every`` steps (k), and at a sub-task completion event, predicted by the
completion head (``source="predicted"``, at the probability ``threshold``, as ``SubtaskTracker``) or
the env's ground truth (``source="env"``). With
``enabled=False`` (the "w/o memory" baseline) nothing lands: the memory stays empty, so UMA only
sees the current frame.

Reads ``("memory", ...)``, ``("next","memory", ...)``, ``"step_count"`` [B,1] and
``("policy","completion_logit")`` [B,1] or ``("task","subtask_done")`` [B,1]; writes
``("next","memory", ...)``, ``("uma","written")`` bool [B,1] and ``("uma","memory_size")`` int64 [B,1]
(live slots after the commit).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gm_rl.memory.ops import where_batch
from gm_rl.modules.subtask_tracker import completion_logit_threshold


def write_due(step_count: torch.Tensor, event: torch.Tensor, every: int) -> torch.Tensor:
    """bool [B]: step_count [B] divisible by ``every`` or a completion event [B]."""
    return (step_count % every == 0) | event


class MemoryCommit(TensorDictModuleBase):
    def __init__(self, memory_keys: list, every: int = 1, source: str = "predicted", enabled: bool = True,
                 threshold: float = 0.5):
        super().__init__()
        self.logit_threshold = completion_logit_threshold(threshold)
        if source not in ("predicted", "env"):
            raise ValueError(f"PolicyConfig.completion_source must be 'predicted' or 'env', got {source!r}")
        if every < 1:
            raise ValueError(f"PolicyConfig.write_every must be >= 1, got {every}")
        self.every, self.source, self.enabled = every, source, enabled
        self.event_key = ("policy", "completion_logit") if source == "predicted" else ("task", "subtask_done")
        self.in_keys = list(memory_keys) + [("next", *k) for k in memory_keys] + ["step_count", self.event_key]
        self.out_keys = [("next", *k) for k in memory_keys] + [("uma", "written"), ("uma", "memory_size")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        event = tensordict.get(self.event_key).reshape(-1)
        event = event > self.logit_threshold if self.source == "predicted" else event.bool()
        step = tensordict.get("step_count").reshape(-1).long()
        write = write_due(step, event, self.every) & self.enabled
        written, old = tensordict.get(("next", "memory")), tensordict.get("memory")
        committed = where_batch(write, written, old.select(*written.keys(True, True)))
        tensordict.set(("next", "memory"), committed)
        tensordict.set(("uma", "written"), write.unsqueeze(-1))
        tensordict.set(("uma", "memory_size"), committed.get("valid").sum(-1, keepdim=True))
        return tensordict
