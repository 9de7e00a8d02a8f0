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

``threshold`` (``PolicyConfig.completion_threshold``) is the probability above which the head's
output counts as a completion; 0.5, the paper's binary signal, by default. Why another value can be
right (docs/RESULTS.md, session 20): traced at 3 sub-tasks on 12 validation seeds, the head fired
early in the second ``pick_place`` in 8 episodes, 7 of them at p = 0.55-0.78 while the gripper was
still trying to grasp the cube; the true completions fired at p > 0.999 but for one at 0.89 (and
one at 0.495, followed by a fire). On 100 evaluation episodes 0.85 cut the early completions from
20 to 12 and scored 75% against 71%, within the noise.

``confirm`` (``PolicyConfig.completion_confirm``, beyond the paper) is how many consecutive steps the
head must fire before tau advances: once per run of fires, when the run reaches ``confirm`` (1, the
default, is the rising edge above). With ``confirm`` > 1 the run's length so far is state too,
``("policy","completion_streak")`` int64 [B,1]. Why (docs/RESULTS.md, session 22): in the validation
traces the early completions during ``pick_place`` were single-step spikes (p 0.5-0.93 at one step
between steps at 0.03-0.28), several on the step the object pointer jumped to a far cube, while
training teaches the head to keep firing after a true completion under the old tau
(``policy.stale_subtask_share``), so a true completion lasts past one step. Measured (session 22,
with ``policy.pointer_filter=0.8``): all 14 validation episodes traced with it succeeded (10 of them
with neither switch), but on the 100 evaluation episodes it scored 89% against the filter's 90%
(paired: 8 won, 9 lost); several early completions fire for 2-3 steps. So it stays off.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gm_rl.modules.gaussian_memory import COMPLETED, STREAK, SUBTASK


def completion_logit_threshold(threshold: float) -> float:
    """The logit above which a completion counts, for a probability ``threshold`` in (0, 1)."""
    if not 0.0 < float(threshold) < 1.0:
        raise ValueError(f"PolicyConfig.completion_threshold must be a probability in (0, 1), got {threshold!r}")
    return math.log(threshold / (1.0 - threshold))


class SubtaskTracker(TensorDictModuleBase):
    in_keys = [SUBTASK, COMPLETED, ("policy", "completion_logit")]
    out_keys = [("next", *SUBTASK), ("next", *COMPLETED)]

    def __init__(self, threshold: float = 0.5, confirm: int = 1):
        super().__init__()
        if isinstance(confirm, bool) or not isinstance(confirm, int) or confirm < 1:
            raise ValueError(f"PolicyConfig.completion_confirm must be an integer >= 1 (consecutive firing steps), got {confirm!r}")
        self.threshold, self.confirm = float(threshold), confirm
        self.logit_threshold = completion_logit_threshold(threshold)
        if confirm > 1:
            self.in_keys = self.in_keys + [STREAK]
            self.out_keys = self.out_keys + [("next", *STREAK)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        fired = tensordict.get(("policy", "completion_logit")) > self.logit_threshold
        if self.confirm == 1:
            rising = fired & ~tensordict.get(COMPLETED).bool()
        else:
            streak = tensordict.get(STREAK, None)
            if streak is None:
                raise KeyError(f"SubtaskTracker(confirm={self.confirm}) reads {STREAK}: register it with memory_primer(cfg) "
                               "built with the same policy.completion_confirm")
            run = torch.where(fired, streak + 1, torch.zeros_like(streak)).clamp(max=self.confirm + 1)
            rising = run == self.confirm  # once per run of fires
            tensordict.set(("next", *STREAK), run)
        tau = tensordict.get(SUBTASK) + rising.long()
        count = tensordict.get(("task", "num_subtasks"), None)
        if count is not None:
            tau = torch.minimum(tau, count.reshape(tau.shape).to(tau.dtype) - 1)
        tensordict.set(("next", *SUBTASK), tau)
        tensordict.set(("next", *COMPLETED), fired)
        return tensordict
