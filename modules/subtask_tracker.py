"""``SubtaskTracker``: the policy's own sub-task index tau, advanced by its completion predictions.

Paper: the completion token is "a binary signal triggering the UMA update"; the predicted
completion also moves the policy to the next sub-task, so tau in the read queries (eq. read_query)
and in the memory's sub-task stamps comes from the policy, not from the simulator. A completion
counts once, on its rising edge (the head may fire on several consecutive frames around an event).
The state lives in the env's tensordict like the memory (``memory_primer`` registers it, zero at reset).

Reads ``("policy","subtask")`` int64 [B,1], ``("policy","completed")`` bool [B,1] and
``("policy","completion_logit")`` [B,1], and ``("task","num_subtasks")`` int64 [B,1] where the
tensordict has it (every GM env does); writes ``("next","policy","subtask")`` and
``("next","policy","completed")``.

tau never passes the last sub-task (``num_subtasks - 1``), as the env's own index does not: the
instruction list's length is known to the policy, and past its end tau would index a sub-task no
training step has shown (a head that fired again during the last sub-task sent tau to 5-8 at 2
sub-tasks, docs/RESULTS.md, session 13).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gm_rl.modules.gaussian_memory import COMPLETED, SUBTASK


class SubtaskTracker(TensorDictModuleBase):
    in_keys = [SUBTASK, COMPLETED, ("policy", "completion_logit")]
    out_keys = [("next", *SUBTASK), ("next", *COMPLETED)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        fired = tensordict.get(("policy", "completion_logit")) > 0
        rising = fired & ~tensordict.get(COMPLETED).bool()
        tau = tensordict.get(SUBTASK) + rising.long()
        count = tensordict.get(("task", "num_subtasks"), None)
        if count is not None:
            tau = torch.minimum(tau, count.reshape(tau.shape).to(tau.dtype) - 1)
        tensordict.set(("next", *SUBTASK), tau)
        tensordict.set(("next", *COMPLETED), fired)
        return tensordict
