"""DAgger: roll the learner out, label every state it visits with the scripted expert, aggregate.

Behaviour cloning trains on the expert's state distribution and is then run on the learner's own,
where its small errors compound into states no demonstration visits (covariate shift). DAgger
(Ross, Gordon & Bagnell, "A Reduction of Imitation Learning and Structured Prediction to No-Regret
Online Learning", AISTATS 2011) fixes the mismatch by asking the expert what it would have done in
the states the learner reaches and training on the union of all such data. It is cheap here: the
scripted experts (``gm_rl.envs.experts``) are stateless functions of the privileged state, so they
label any state, including ones they would never have reached themselves.

A rollout step with mixing rate ``beta`` (the paper's beta_i): the expert's action is always
recorded as the label (``"action"`` in the stored episode, what BC fits); the action *executed* is
the expert's with probability ``beta`` and the learner's otherwise (stored as
``"executed_action"``). Episodes are stored in the demonstration format (``gm_rl.data.demos``),
failures included (they hold the states that matter most), so ``DemoDataset`` and
``gm_rl.bc.cache_dataset`` read them unchanged; collection is resumable per seed index like demos.
"""
from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase

_LEARNERS: dict = {}  # checkpoint path -> policy, per process: building one costs seconds


def _learner(checkpoint: str, overrides=()):
    key = (checkpoint, tuple(overrides))
    if key not in _LEARNERS:
        from gm_rl.policy import load_policy

        _LEARNERS[key] = load_policy(checkpoint, overrides)[0]
    return _LEARNERS[key]


class MixturePolicy:
    """pi_i = beta * expert + (1 - beta) * learner, per step, recording the expert's label.

    Called on a single-env step tensordict (batch [] or [1]) that carries the learner's recurrent
    state (an env built with ``make_env(..., memory=cfg)``). Writes ``"action"`` (the one executed,
    [.., 7]) and the expert's label under ``label_key`` for ``record_episode``.
    """

    label_key = "expert_action"

    def __init__(self, expert, learner, beta: float, seed: int):
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta is the probability of executing the expert's action: expected [0, 1], got {beta}")
        self.expert, self.learner, self.beta = expert, learner, float(beta)
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        label = self.expert(td.select(*self.expert.in_keys).clone()).get("action")
        with torch.no_grad():
            td = self.learner(td)
        if torch.rand((), generator=self.generator).item() < self.beta:
            td.set("action", label.to(td.get("action").dtype))
        td.set(self.label_key, label)
        return td


def mixture_policy(env, seed: int, *, checkpoint: str, beta: float, overrides=()) -> MixturePolicy:
    """Policy factory for ``collect_demos`` (picklable through ``functools.partial``)."""
    from gm_rl.envs import make_expert

    torch.manual_seed(seed)  # the diffusion head's sampling noise: a rerun of seed index i is the same episode
    return MixturePolicy(make_expert(env), _learner(checkpoint, overrides), beta, seed)


def collect_dagger(out, env_id: str, checkpoint: str, episodes: int, *, beta: float, num_subtasks, seed: int,
                   max_episode_steps: int, cameras: str | None = None, image_size: int | None = None,
                   workers: int = 1, progress: bool = True, overrides=()) -> dict:
    """Roll ``checkpoint``'s policy out on seed indices ``0..episodes-1`` (seeds ``seed + i``) with
    mixing rate ``beta`` and store the expert-labelled episodes in dataset ``out`` (resumable).

    The learner's memory is carried by the env (``memory=`` its config); ``max_episode_steps``
    bounds a lost learner's rollout; ``cameras`` and ``image_size`` default to the rig the checkpoint
    was trained on; ``overrides``: ``--set``-style config overrides of the learner (e.g.
    ``policy.residual=False``). Returns ``collect_demos``' summary."""
    from gm_rl.data.demos import collect_demos

    from gm_rl.policy import load_policy

    _, cfg, state = load_policy(checkpoint, overrides)
    trained = state.get("args", {})
    cameras = cameras or trained.get("cameras", "three_view")
    image_size = image_size or trained.get("image_size", 64)
    factory = functools.partial(mixture_policy, checkpoint=str(checkpoint), beta=beta, overrides=tuple(overrides))
    return collect_demos(out, env_id, episodes, num_subtasks=num_subtasks, cameras=cameras, image_size=image_size,
                         workers=workers, seed=seed, only_success=False, max_episode_steps=max_episode_steps,
                         policy_factory=factory, env_kwargs={"memory": cfg}, progress=progress,
                         label_key=MixturePolicy.label_key)
