"""Sequence-mode behaviour cloning: the policy's modules over [B, T] demonstration episodes with the
memory threaded through time (DESIGN section 1, paper section "End-to-End Training").

Each step t runs ReadQueries -> GaussianMemory (UMA read + write) -> VisualTokenizer ->
ProprioEncoder -> Backbone -> heads (in the policy's order: the 2D token memory variant,
``policy.memory_type="token2d"``, runs the VisualTokenizer before its TokenMemory) on the cached
frozen-encoder outputs of step t and the memory
that step t-1 wrote, so the action loss reaches the write gates (L_action -> Z_mem -> UMA ->
A_match, eta, e). Back-propagation is truncated every ``tbptt`` steps (one optimiser step per
window; the memory is detached between windows). Writes land every ``write_every`` steps and at
the demonstration's completion events (teacher forcing of the completion signal).

Shapes: a cached episode is a TensorDict [T]; a batch is [B, T] with ``mask`` [B, T] (False on
padding past an episode's end).

Data-parallel training (``torchrun``): every rank builds the same global batch, draws the same
diffusion noise for it (``DiffusionActionHead.draw_noise``, one draw per episode and step, so a
sample's loss does not depend on the rank it lands on) and trains on its shard ``batch[rank::world]``.
Each loss term is the rank's numerator over the denominator summed across ranks, and the gradients
are summed across ranks (one flat ``all_reduce``; this is what ``DistributedDataParallel`` does, done
by hand because one optimiser step here spans many forward calls of several modules). The update
therefore equals a single process's on the global batch, up to float summation order.
"""
from __future__ import annotations

import math

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from tqdm import tqdm

from gm_rl.ghost_replay import GOAL_KEYS, check_ghost_config, replay_ghosts, with_ghosts
from gm_rl.losses import (existence_loss, insertion_labels, insertion_loss, moved_bodies, proposal_loss, seen_bodies,
                          static_bodies, temporal_loss, update_loss)
from gm_rl.memory.ops import where_batch
from gm_rl.modules.action_head import CompletionHead, DiffusionActionHead
from gm_rl.modules.action_prior import GRIPPER_LOGIT, PRIOR, PointerActionPrior, prior_loss
from gm_rl.modules.backbone import Backbone
from gm_rl.modules.gaussian_encoder import GaussianEncoder
from gm_rl.modules.gaussian_labeler import GaussianLabeler
from gm_rl.modules.gaussian_memory import SUBTASK, GaussianMemory, ReadQueries
from gm_rl.modules.gaussian_tokens import pool_objects
from gm_rl.modules.memory_commit import write_due
from gm_rl.modules.proprio_encoder import ProprioEncoder
from gm_rl.modules.target_head import (TargetHead, TargetPointer, goal_slot, looks_apart, named_colour, pointer_loss,
                                      target_offsets, target_slot)
from gm_rl.modules.text_encoder import TextEncoder
from gm_rl.modules.token_memory import TokenMemory
from gm_rl.modules.visual_tokenizer import VisualTokenizer
from gm_rl.policy import find_module

OBS_KEEP = [("obs", "rgb"), ("obs", "depth"), ("obs", "intrinsics"), ("obs", "cam2world"), ("obs", "proprio")]
TASK_KEEP = [("task", "subtask"), ("task", "subtask_done")]
TARGET_KEYS = [("privileged", "target_pose"), ("privileged", "goal_pos")]  # L_target's labels, where a task has them


LR_SCHEDULES = ("constant", "cosine")


def learning_rate(base: float, iteration: int, total: int, schedule: str = "constant", final: float = 0.05) -> float:
    """The learning rate of optimiser step ``iteration`` (0-based) of ``total``: ``base`` throughout
    ("constant"), or a half cosine from ``base`` down to ``final * base`` at the last step ("cosine",
    Loshchilov & Hutter 2017, without restarts). A pure function of the iteration, so a resumed run
    needs no scheduler state."""
    if schedule not in LR_SCHEDULES:
        raise ValueError(f"lr schedule must be one of {LR_SCHEDULES}, got {schedule!r}")
    if schedule == "constant" or total <= 1:
        return base
    progress = min(max(iteration, 0), total - 1) / (total - 1)
    return base * (final + (1 - final) * 0.5 * (1 + math.cos(math.pi * progress)))


def action_chunks(actions: torch.Tensor, horizon: int):
    """actions [T, A] -> chunks [T, H, A] (step t: actions t..t+H-1) and mask [T, H] (False past the end)."""
    t = actions.shape[0]
    idx = torch.arange(t).unsqueeze(1) + torch.arange(horizon)
    mask = idx < t
    return actions[idx.clamp(max=t - 1)], mask


@torch.no_grad()
def cache_episode(episode: TensorDictBase, encoder: GaussianEncoder | None, text: TextEncoder, horizon: int,
                  chunk: int = 32, keep=(), cube_colours: dict | None = None):
    """What training reads of one decoded demo episode [T]: frozen-encoder outputs, labels, text
    embeddings, action chunks, and the body-motion masks of the memory losses. ``encoder=None`` (a
    policy without Gaussians: ``policy.memory_type="token2d"`` without the pointer): observations only,
    no encoder outputs.
    ``keep``: more keys of the episode copied as they are (e.g. a scripted expert's privileged inputs).
    ``cube_colours``: the task's {colour name: rgb} (``GMTaskEnv.cube_colours``): the label of the
    pointer's memory cue colour, ``named_colour`` [T,3] and ``named_colour_mask`` [T] (``target_head.named_colour``)."""
    labeler = GaussianLabeler()
    parts = []
    if encoder is None:
        parts.append(episode.select(*OBS_KEEP, ("privileged", "object_pose"), strict=True).clone())
    for start in range(0, episode.shape[0] if encoder is not None else 0, chunk):
        td = episode[start:start + chunk].select(*OBS_KEEP, ("obs", "segmentation"), ("privileged", "segmentation"),
                                                  ("privileged", "object_pose"), strict=True).clone()
        labeler(encoder(td))
        parts.append(td.exclude(("obs", "segmentation"), ("privileged", "segmentation")))
    out = torch.cat(parts)
    instructions = _strings(episode.get(("task", "instruction")))
    out.set(("task", "text_embedding"), text.embed(instructions))
    if cube_colours:
        rgb, has = named_colour(instructions, cube_colours)
        out.set("named_colour", rgb)
        out.set("named_colour_mask", has)
    for key in [*TASK_KEEP, *keep]:
        out.set(key, episode.get(key))
    if all(k in episode.keys(True, True) for k in TARGET_KEYS):
        tcp = episode.get(("obs", "proprio"))[..., -7:-4].float()
        out.set("target_offset", target_offsets(*(episode.get(k).float() for k in TARGET_KEYS), tcp))
        if encoder is not None:  # the pointer's labels: the tokens of the sub-task's object and goal
            out.set("target_slot", target_slot(out.get(("live", "group")), out.get(("live", "label", "body_id")),
                                               out.get(("privileged", "object_pose")),
                                               episode.get(("privileged", "target_pose")).float(), encoder.cfg.max_objects))
            slot = out.get("target_slot")
            held = episode.get(("privileged", "is_grasped"), torch.zeros_like(slot)).reshape(-1).bool()
            out.set("goal_slot", goal_slot(out.get(("objects", "centroid")), out.get(("objects", "mask")),
                                           episode.get(("privileged", "goal_pos")).float(),
                                           torch.where(held, slot, torch.full_like(slot, -1))))
    chunks, chunk_mask = action_chunks(episode.get("action").float(), horizon)
    out.set("action_chunk", chunks)
    out.set("chunk_mask", chunk_mask)
    out.set("moved", moved_bodies(out.get(("privileged", "object_pose"))).expand(out.shape[0], -1).clone())
    out.set("mask", torch.ones(out.shape[0], dtype=torch.bool))
    return out


def _strings(value) -> list:
    if hasattr(value, "tolist"):
        value = value.tolist()
    return [value] if isinstance(value, str) else list(value)


def collate(episodes: list) -> TensorDictBase:
    """Pad cached episodes [T_i] to the longest (repeating the last step, ``mask`` False) -> [B, T]."""
    length = max(e.shape[0] for e in episodes)
    padded = []
    for e in episodes:
        idx = torch.arange(length).clamp(max=e.shape[0] - 1)
        p = e[idx]
        p.set("mask", torch.arange(length) < e.shape[0])
        padded.append(p)
    return torch.stack(padded)


LOSS_TERMS = ("action", "complete", "update", "temporal", "target", "prior", "insert", "exist", "propose")
MEMORY_TERMS = ("update", "temporal", "insert", "exist", "propose")  # terms that need a written memory (zero in single steps)


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


class SequenceBC:
    """Optimiser steps on demonstrations: ``step(batch [B, T])`` (sequence mode, one step per tbptt
    window) and ``single_step(batch [B])`` (shuffled single steps); each returns a dict of mean losses.

    Under an initialised ``torch.distributed`` process group, ``step`` takes the *global* batch
    (the same on every rank) and trains on this rank's shard (module docstring).

    ``memory_only``: run only the read queries and the memory (UMA + writer) and train on the
    memory terms alone (L_update, L_temporal, L_insert, L_exist; ``recipes/memory_fit.py``): the write stream
    learns to track the scene before, and without, any action loss."""

    def __init__(self, policy, optimizer, tbptt: int = 16, grad_clip: float = 1.0, memory_only: bool = False):
        cfg = policy.config
        self.cfg, self.policy, self.optimizer = cfg, policy, optimizer
        self.tbptt, self.grad_clip, self.memory_only = tbptt, grad_clip, memory_only
        self.rank, self.world = (dist.get_rank(), dist.get_world_size()) if _distributed() else (0, 1)
        self.device = next(policy.parameters()).device  # batches move here; the cache stays on the CPU
        self.read = find_module(policy, ReadQueries)
        self.memory = _find_memory(policy)  # GaussianMemory, or TokenMemory (policy.memory_type="token2d")
        self.visual = find_module(policy, VisualTokenizer)
        self.proprio = find_module(policy, ProprioEncoder)
        self.backbone = find_module(policy, Backbone)
        self.head = find_module(policy, DiffusionActionHead)
        self.completion = find_module(policy, CompletionHead)
        heads = [m for m in policy.module if isinstance(m, (TargetPointer, TargetHead))]  # (make_policy picks one)
        self.target = heads[0] if heads else None
        priors = [m for m in policy.module if isinstance(m, PointerActionPrior)]
        self.prior = priors[0] if priors else None
        self.params = [p for p in policy.parameters() if p.requires_grad]

    def _in_policy_order(self, *modules):
        """``modules`` (None skipped) sorted by their position in the policy."""
        position = {id(m): i for i, m in enumerate(self.policy.module)}
        return sorted((m for m in modules if m is not None), key=lambda m: position[id(m)])

    def forward_step(self, td: TensorDictBase) -> TensorDictBase:
        td.set(SUBTASK, td.get(("task", "subtask")))  # teacher forcing of the policy's own tau
        rest = () if self.memory_only else (self.visual, self.proprio, self.backbone, self.completion, self.target,
                                            self.prior)
        for module in self._in_policy_order(self.read, self.memory, *rest):
            td = module(td)
        return td

    def step_losses(self, td: TensorDictBase, old_memory: TensorDictBase, pose_before: torch.Tensor):
        """Losses of one time step [B] after ``forward_step``; returns (dict of scalars, committed memory)."""
        p = self.cfg.policy
        mask = td.get("mask")
        if self.memory_only:
            zero = torch.zeros((), device=self.device)
            parts = {k: (zero, zero) for k in LOSS_TERMS if k not in MEMORY_TERMS}
        else:
            parts = self._head_parts(td)
        written = td.get(("next", "memory"))
        if p.memory:
            write = write_due(td.get("step_count").reshape(-1), td.get(("task", "subtask_done")).reshape(-1).bool(), p.write_every)
            new_memory = where_batch(write & mask, written, old_memory)
        else:
            write, new_memory = torch.zeros_like(mask), old_memory
        if p.memory_type == "token2d":
            # L_update and L_temporal supervise Gaussian positions against the labels that follow each
            # Gaussian (("memory","label", ...)); a 2D token bank has neither positions nor labels
            zero = torch.zeros((), device=self.device)
            parts.update({k: (zero, zero) for k in MEMORY_TERMS})
            return self._reduce(parts), new_memory
        pose = td.get(("privileged", "object_pose"))
        parts["update"] = update_loss(written, pose, td.get("moved"), p.relevance_weight, parts=True)
        parts["temporal"] = temporal_loss(written, old_memory, static_bodies(pose, pose_before), parts=True)
        labels = insertion_labels(td.get(("live", "group")), td.get(("live", "label", "body_id")),
                                  td.get(("live", "mean")), td.get(("objects", "mask")), old_memory,
                                  robot=p.insert_robot_label, by_gaussians=p.insert_weight == "gaussian",
                                  balanced=p.insert_weight == "balanced")
        parts["insert"] = insertion_loss(td.get(("uma", "p_new")), *labels, parts=True)
        parts["exist"] = existence_loss(written, pose, td.get("step_count"), parts=True)
        seen = seen_bodies(td.get(("live", "label", "body_id")), td.get(("live", "group")), pose.shape[1])
        seen = seen & (write & mask).unsqueeze(-1)  # a step that does not write proposes nothing
        parts["propose"] = proposal_loss(old_memory, td.get(("uma", "displacement")), pose, td.get("moved"), seen,
                                         p.relevance_weight, parts=True)
        return self._reduce(parts), new_memory

    def _head_parts(self, td: TensorDictBase) -> dict:
        """(numerator, denominator) of the action and completion losses of one step [B]."""
        mask = td.get("mask")
        chunk_mask = td.get("chunk_mask") & mask.unsqueeze(-1)
        prior = td.get(PRIOR) if self.prior is not None else None
        return {
            "action": self.head.loss(td.get(("policy", "context")), td.get("action_chunk"), chunk_mask,
                                     noise=td.get("diffusion_noise", None), k=td.get("diffusion_k", None), parts=True,
                                     prior=prior),
            "prior": self._prior_parts(td, prior, mask),
            "complete": CompletionHead.loss(td.get(("policy", "completion_logit")), td.get(("task", "subtask_done")),
                                            mask, parts=True),
            "target": self._target_parts(td, mask),
        }

    def _target_parts(self, td: TensorDictBase, mask: torch.Tensor):
        """L_target's (numerator, denominator); (0, 0) without the head or without labels."""
        if self.target is None or "target_offset" not in td.keys():
            zero = torch.zeros((), device=self.device)
            return zero, zero
        if isinstance(self.target, TargetPointer):
            p = self.cfg.policy
            goal = td.get("goal_slot", None) if p.pointer_goal_label else None
            looks_goal = None
            looks = td.get(("policy", "goal_attention_looks"), None) if p.pointer_goal_dropout_aux else None
            if looks is not None:  # (training mode only)
                centroid, tokens = td.get(("objects", "centroid")), looks.shape[-1]
                colour = pool_objects(td.get(("live", "color")).to(centroid.dtype), td.get(("live", "group")), tokens)
                goal = goal.reshape(-1)
                # a ghost's goal (a label >= N_o, TargetPointer(ghosts=True)) has no looks-only label
                on_token = torch.where(goal < tokens, goal, torch.full_like(goal, -1))
                apart = looks_apart(colour, centroid, td.get(("objects", "mask")), on_token)
                looks_goal = torch.where(apart, on_token, torch.full_like(goal, -1))
            num, den = pointer_loss(td.get(("policy", "target_offset")), td.get("target_offset"),
                                    td.get(("policy", "target_attention")), td.get("target_slot", None), mask, parts=True,
                                    goal=goal, goal_looks=looks, looks_goal=looks_goal, looks_weight=p.pointer_goal_token_dropout,
                                    object_looks=td.get(("policy", "object_attention_looks"), None),
                                    object_looks_weight=p.lambda_object_colour)
            if p.lambda_goal_memory_colour > 0 and "named_colour" in td.keys():
                # the memory cue's colour on the named cube's palette colour (target_head.named_colour)
                err = (td.get(("policy", "goal_memory_colour")) - td.get("named_colour").to(num.dtype)).pow(2).sum(-1)
                has = td.get("named_colour_mask").reshape(-1) & mask.reshape(-1)
                num = num + p.lambda_goal_memory_colour * (err.reshape(-1) * has).sum()
            return num, den
        return TargetHead.loss(td.get(("policy", "target_offset")), td.get("target_offset"), mask, parts=True)

    def _prior_parts(self, td: TensorDictBase, prior, mask: torch.Tensor):
        """The action prior's (numerator, denominator) on the expert's next action; (0, 0) without one."""
        if prior is None:
            zero = torch.zeros((), device=self.device)
            return zero, zero
        return prior_loss(prior, td.get(("policy", "prior_position")), td.get("action_chunk")[:, 0], mask, parts=True,
                          gripper_logit=td.get(GRIPPER_LOGIT, None))

    def _reduce(self, parts: dict) -> dict:
        """{term: (numerator, denominator)} -> {term: numerator / denominator summed over ranks}."""
        den = torch.stack([parts[k][1].detach().float() for k in LOSS_TERMS])
        if self.world > 1:
            dist.all_reduce(den)
        return {k: parts[k][0] / den[i].clamp(min=1.0).to(parts[k][0].dtype) for i, k in enumerate(LOSS_TERMS)}

    def weighted(self, losses: dict):
        """The paper's total L from its four terms, plus lambda_target L_target, lambda_prior L_prior,
        lambda_insert L_insert, lambda_exist L_exist and lambda_propose L_propose (tensors or floats)."""
        p = self.cfg.policy
        return (losses["action"] + p.lambda_complete * losses["complete"]
                + p.lambda_temporal * losses["temporal"] + p.lambda_update * losses["update"]
                + p.lambda_target * losses["target"] + p.lambda_prior * losses["prior"]
                + p.lambda_insert * losses["insert"] + p.lambda_exist * losses["exist"]
                + p.lambda_propose * losses["propose"])

    def _sum_gradients(self) -> None:
        """Sum gradients over ranks in one flat all_reduce. A parameter with a gradient on any rank
        gets one on every rank (zeros where it had none), so every rank's optimiser steps the same set."""
        has = torch.tensor([p.grad is not None for p in self.params], dtype=torch.float32, device=self.device)
        dist.all_reduce(has, op=dist.ReduceOp.MAX)
        used = [p for p, h in zip(self.params, has.tolist()) if h > 0]
        for p in used:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in used])
        dist.all_reduce(flat)
        offset = 0
        for p in used:
            p.grad.copy_(flat[offset:offset + p.numel()].view_as(p))
            offset += p.numel()

    def _optimize(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.world > 1:
            self._sum_gradients()
        torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip)
        self.optimizer.step()

    def _prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """Draw the diffusion noise for the whole (global) batch from torch's global generator (seed
        it per iteration for reproducible runs), then take this rank's shard, on the device."""
        noise, k = self.head.draw_noise(*batch.shape)
        batch = batch.clone(False)
        batch.set("diffusion_noise", noise)
        batch.set("diffusion_k", k)
        if self.world > 1:
            if batch.shape[0] % self.world:
                raise ValueError(f"batch of {batch.shape[0]} cannot be split over {self.world} ranks; "
                                 f"use a multiple of the world size")
            batch = batch[self.rank::self.world]
        return batch.to(self.device)

    def single_step(self, batch: TensorDictBase) -> dict:
        """One optimiser step on shuffled single steps [B] (``sample_steps``), each with an empty
        memory: L_action + lambda_c L_complete (no memory term: nothing has been written).

        For the memory-off model this *is* sequence-mode training (its memory is never written, so
        steps are independent), at a fraction of the cost and with decorrelated batches; for the
        full model it pre-trains everything but the memory's recurrence."""
        batch = self._prepare(batch)
        b = batch.shape[0]
        td = batch.clone(False)
        td.set("memory", with_ghosts(self.memory.initial_state(b, device=self.device), batch))
        td.set("write_memory", torch.zeros(b, 1, dtype=torch.bool, device=self.device))  # nothing reads a write
        td = self.forward_step(td)
        zero = torch.zeros((), device=self.device)
        parts = self._head_parts(td)
        p = self.cfg.policy
        if p.stale_subtask_share > 0:
            stale = self._stale_completion_parts(batch, p.stale_subtask_share, p.stale_subtask_window)
            parts["complete"] = tuple(a + b for a, b in zip(parts["complete"], stale))
        losses = self._reduce({**parts, **{k: (zero, zero) for k in MEMORY_TERMS}})
        self._optimize(self.weighted(losses))
        totals = torch.stack([losses[k].detach().float() for k in LOSS_TERMS])
        if self.world > 1:
            dist.all_reduce(totals)
        out = {k: float(v) for k, v in zip(LOSS_TERMS, totals)}
        out["loss"] = float(self.weighted(out))
        return out

    def _stale_completion_parts(self, batch: TensorDictBase, share: float, window: int):
        """L_complete's (numerator, denominator) on ``stale_subtask_steps``: the head should fire there.
        These positives are common (a share of the batch, not one step per sub-task), so they get no
        positive weight; their denominator joins the event steps'."""
        stale = stale_subtask_steps(batch, share, window)
        if stale is None:
            zero = torch.zeros((), device=self.device)
            return zero, zero
        n = stale.shape[0]
        stale.set("memory", with_ghosts(self.memory.initial_state(n, device=self.device), stale))
        stale.set("write_memory", torch.zeros(n, 1, dtype=torch.bool, device=self.device))
        logit = self.forward_step(stale).get(("policy", "completion_logit"))
        return CompletionHead.loss(logit, torch.ones_like(logit), stale.get("mask"), pos_weight=1.0, parts=True)

    def _advance(self, batch: TensorDictBase, memory: TensorDictBase, t: int):
        """Step t of a prepared [B, T] batch, reading ``memory``: (losses of the step, committed memory,
        the step's outputs [B])."""
        td = batch[:, t].clone(False)
        td.set("memory", memory)
        td.set("step_count", torch.full((batch.shape[0], 1), t, dtype=torch.int64, device=self.device))
        td = self.forward_step(td)
        before = batch[:, max(t - 1, 0)].get(("privileged", "object_pose"))
        return (*self.step_losses(td, memory, before), td)

    def _rollout(self, batch: TensorDictBase):
        """Yield (losses, outputs [B]) for every step of a [B, T] batch from each episode's start, the
        memory threaded through time and committed as in ``step`` (no truncation, no optimiser step)."""
        batch = self._prepare(batch)
        memory = self.memory.initial_state(batch.shape[0], device=self.device)
        for t in range(batch.shape[1]):
            losses, memory, td = self._advance(batch, memory, t)
            yield losses, td

    @torch.no_grad()
    def evaluate(self, batch: TensorDictBase) -> dict:
        """Mean losses per step of a [B, T] batch from each episode's start, with no gradient and no
        optimiser step (e.g. a held-out set): {term: float}."""
        steps = [losses for losses, _ in self._rollout(batch)]
        return {k: float(torch.stack([s[k] for s in steps]).mean()) for k in LOSS_TERMS}

    @torch.no_grad()
    def replay(self, batch: TensorDictBase) -> list:
        """Every step's outputs (a list of T TensorDicts [B]) of a [B, T] batch run as ``evaluate`` runs
        it: what a sequence-trained read of the memory sees (``recipes/label_fit.py --memory``)."""
        return [td for _, td in self._rollout(batch)]

    def step(self, batch: TensorDictBase) -> dict:
        """Train on a [B, T] batch from each episode's start; one optimiser step per tbptt window."""
        batch = self._prepare(batch)
        b, horizon = batch.shape
        memory = self.memory.initial_state(b, device=self.device)
        totals, windows = torch.zeros(len(LOSS_TERMS), device=self.device), 0
        for start in range(0, horizon, self.tbptt):
            memory = memory.detach()
            window = []
            for t in range(start, min(start + self.tbptt, horizon)):
                losses, memory, _ = self._advance(batch, memory, t)
                window.append(losses)
            mean = {k: torch.stack([w[k] for w in window]).mean() for k in LOSS_TERMS}
            self._optimize(self.weighted(mean))
            totals += torch.stack([mean[k].detach().float() for k in LOSS_TERMS])
            windows += 1
        if self.world > 1:
            dist.all_reduce(totals)  # each rank's terms are its share of the global mean
        out = {k: float(v) / windows for k, v in zip(LOSS_TERMS, totals)}
        out["loss"] = float(self.weighted(out))
        return out


def _find_memory(policy):
    """The policy's memory module: its GaussianMemory or its TokenMemory."""
    for module in policy.module:
        if isinstance(module, (GaussianMemory, TokenMemory)):
            return module
    raise KeyError("no GaussianMemory or TokenMemory in the policy")


def find_encoder(policy):
    """The policy's GaussianEncoder, or None (a token2d policy without the pointer has none)."""
    try:
        return find_module(policy, GaussianEncoder)
    except KeyError:
        return None


def sample_steps(episodes: list, pool: list, batch_size: int, generator: torch.Generator) -> TensorDictBase:
    """``batch_size`` single steps [B] drawn uniformly over the steps of cached episodes ``pool``
    (indices into ``episodes``), with ``step_count`` [B,1] = each step's index in its episode and
    ``steps_in_subtask`` [B,1] = steps since its sub-task began (0 on the first step of a sub-task)."""
    lengths = torch.tensor([episodes[i].shape[0] for i in pool], dtype=torch.float64)
    picks = torch.multinomial(lengths, batch_size, replacement=True, generator=generator)
    steps = []
    for p in picks.tolist():
        episode = episodes[pool[p]]
        t = int(torch.randint(episode.shape[0], (1,), generator=generator))
        step = episode[t]
        step.set("step_count", torch.tensor([t]))
        subtask = episode.get(("task", "subtask")).reshape(-1)
        step.set("steps_in_subtask", torch.tensor([t - int((subtask == subtask[t]).nonzero()[0])]))
        steps.append(step)
    return torch.stack(steps)


def stale_subtask_steps(batch: TensorDictBase, share: float, window: int) -> TensorDictBase | None:
    """Up to ``round(share * B)`` steps of a single-step batch [B] taken in the first ``window`` steps
    of a sub-task tau >= 1, with ``("task","subtask")`` set one behind (tau - 1, a sub-task already
    done): [n], or None where the batch has none.

    Why (beyond the paper): the completion label fires on one step per sub-task, and teacher forcing
    moves tau on at that step, so training never shows the head a state whose sub-task is done while
    the policy's own tau has not moved. Closed loop that is exactly the state after a missed event,
    and the head stayed silent there for 56 steps (docs/RESULTS.md, session 13) while the pointer went
    on serving the finished sub-task. These steps teach it to fire there (``SequenceBC.single_step``,
    ``policy.stale_subtask_share``); the window keeps them to the states such a lag reaches."""
    if "steps_in_subtask" not in batch.keys():
        raise KeyError("stale_subtask_steps needs 'steps_in_subtask' [B,1] in the batch (sample_steps writes it)")
    subtask = batch.get(("task", "subtask")).reshape(-1)
    since = batch.get("steps_in_subtask").reshape(-1)
    eligible = ((subtask >= 1) & (since < window)).nonzero().reshape(-1)[:max(1, round(share * batch.shape[0]))]
    if eligible.numel() == 0:
        return None
    stale = batch[eligible].clone()
    stale.set(("task", "subtask"), stale.get(("task", "subtask")) - 1)
    return stale


def fit_normalizers(policy, episodes: list) -> None:
    """Set the policy's input statistics from cached training episodes (proprio standardisation, and
    the instruction embedding's for ``TargetPointer``'s goal colour, where it has one)."""
    find_module(policy, ProprioEncoder).set_statistics(torch.cat([e.get(("obs", "proprio")) for e in episodes]))
    for module in policy.module:
        if isinstance(module, TargetPointer):
            module.set_text_statistics(torch.cat([e.get(("task", "text_embedding")) for e in episodes]))


def task_cube_colours(env_id) -> dict:
    """The registered task ``env_id``'s ``cube_colours`` ({} for another env or none)."""
    from gm_rl.data.demos import task_class

    return dict(getattr(task_class(env_id), "cube_colours", {}) or {})


def cache_dataset(dataset, policy, indices=None, progress: bool = True, relabel: bool = False,
                  expert_inputs: bool = False, cache_dir=None) -> list:
    """Cache every (or the listed) episode of a ``DemoDataset`` for ``SequenceBC``: list of [T_i].

    ``relabel``: first replace each episode's actions by the current scripted expert's
    (``gm_rl.data.relabel``), e.g. after an expert changed. ``expert_inputs``: keep the expert's
    privileged inputs in the cache (``gm_rl.data.tcp_jitter`` relabels moved steps with them).
    ``cache_dir``: keep the result on disk there and reuse it when nothing it depends on changed
    (``gm_rl.data.episode_cache``; the same episodes, bytes for bytes)."""
    from gm_rl.data.relabel import expert_for, relabel_actions

    encoder = find_encoder(policy)
    text = find_module(policy, TextEncoder)
    indices = range(len(dataset)) if indices is None else indices
    if cache_dir:
        from gm_rl.config import as_dict
        from gm_rl.data import episode_cache

        try:
            radius = find_module(policy, TargetPointer).ghost_radius  # (replay_ghosts reads it)
        except KeyError:
            radius = None
        key = episode_cache.cache_key(dataset, list(indices), encoder=encoder, text=text, ghost_radius=radius,
                                      config=as_dict(policy.config), flags=dict(relabel=relabel, expert_inputs=expert_inputs))
        return episode_cache.cached(cache_dir, key, encoder, progress=progress, compute=lambda: cache_dataset(
            dataset, policy, indices, progress=progress, relabel=relabel, expert_inputs=expert_inputs))
    expert = expert_for(dataset) if relabel or expert_inputs else None
    keep = tuple(expert.in_keys) if expert_inputs else ()
    ghosts = policy.config.policy.pointer_ghosts
    if ghosts:  # the goal pointer's ghost candidates, replayed once over the cache (gm_rl.ghost_replay)
        check_ghost_config(policy.config)
        keep = keep + tuple(k for k in GOAL_KEYS if k not in keep)
    out = []
    for i in tqdm(list(indices), desc="caching encoder outputs", disable=not progress):
        episode = dataset.episode(i)
        if relabel:
            relabel_actions(episode, expert)
        out.append(cache_episode(episode, encoder, text, policy.config.policy.horizon, keep=keep,
                                 cube_colours=task_cube_colours(dataset.metas[i].get("env_id"))))
    if ghosts:
        replay_ghosts(out, policy, progress=progress)
    return out
