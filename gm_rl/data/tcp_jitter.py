"""TCP jitter: single training steps moved off the expert's path and labelled by the expert there.

Behaviour cloning sees only the states the expert visited, and a policy that drifts a few
centimetres off them meets states it was never labelled on: session 10's policies hovered 3.5-5 cm
above the cube, where their prior rose while the expert says "descend" (docs/RESULTS.md). DAgger
collects such states in the simulator, a round at a time. This builds them offline instead, for
the part of the state the prior's label depends on most: the TCP position relative to the object
and the goal. The idea is DART's (Laskey et al. 2017: inject noise so that the demonstrations cover
the learner's errors) and ChauffeurNet's synthesised perturbations (Bansal et al. 2018), here done
on recorded single steps with the scripted expert as the labeller, as ``gm_rl.data.relabel`` does.

What moves: the TCP position in the observed proprio (``("obs","proprio")[..., -7:-4]``, which the
pointer's offsets are measured from) and in the expert's privileged input; the pointer's label
``target_offset`` (object - TCP, goal - TCP) follows. What does not: the images (the arm is drawn
where it was), the joint angles, the object poses. The scripted experts' position action depends
on the TCP only through those offsets (and, while an object is held, not at all: the carry moves
the held object), so the new label is the label of a state the policy can be in. The price is
that the images and joint angles disagree with the proprio's TCP on the moved steps.

Measured (docs/RESULTS.md, session 11): with ``--tcp-jitter 0.02`` the HiddenBin policy did worse,
not better (3% against 10% at 2 sub-tasks, and 3% against 20% after one DAgger round). In the
traces the pointer's object error was ~2 cm, and jitter does not change that error (session 12
found the grasp tolerates the encoder's ~1 cm; the rest came from the pointer's softmax mix). Off by default (``--tcp-jitter`` in ``recipes/bc_curriculum.py``); beyond the
paper.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from gm_rl.modules.target_head import CLIP, UNIT

TCP_POSE = ("privileged", "tcp_pose")
PROPRIO = ("obs", "proprio")
TCP_SLICE = slice(-7, -4)  # the TCP position in the proprio vector (gm_rl.envs.observations)
MIN_TCP_Z = 0.005  # metres: a jittered TCP stays above the table top


@torch.no_grad()
def jitter_tcp(batch: TensorDictBase, expert, sigma: float, share: float, generator: torch.Generator) -> TensorDictBase:
    """A copy of single steps ``batch`` [B] with a random ``share`` of them moved and relabelled.

    Each chosen step's TCP is moved by ``delta ~ N(0, sigma^2 I)`` metres (its height kept above
    ``MIN_TCP_Z``); ``action_chunk[:, 0]`` becomes ``expert``'s action at the moved state and the
    rest of its chunk is masked out (the expert's later actions from there are unknown);
    ``target_offset`` [B, 6] (0.1 m units) shifts by ``-delta``. Returns the copy, with
    ``tcp_jittered`` [B] bool marking the moved steps, and leaves ``batch`` as it was. Raises
    ``KeyError`` naming the keys a step lacks."""
    if not 0.0 <= share <= 1.0 or sigma < 0:
        raise ValueError(f"tcp jitter needs sigma >= 0 and 0 <= share <= 1, got sigma={sigma}, share={share}")
    needed = [PROPRIO, "action_chunk", "chunk_mask", *expert.in_keys]
    missing = [k for k in needed if k not in batch.keys(True, True)]
    if missing:
        raise KeyError(f"tcp jitter: the batch lacks {missing} (cache the episodes with the expert's inputs: "
                       f"cache_dataset(..., expert_inputs=True))")
    out = batch.clone()
    b = batch.shape[0]
    chosen = torch.rand(b, generator=generator) < share
    out.set("tcp_jittered", chosen)
    if not chosen.any():
        return out
    tcp_pose = out.get(TCP_POSE).float()
    moved = tcp_pose[:, :3] + torch.randn(b, 3, generator=generator) * sigma
    moved[:, 2] = moved[:, 2].clamp(min=MIN_TCP_Z)
    delta = torch.where(chosen.unsqueeze(-1), moved - tcp_pose[:, :3], torch.zeros_like(moved))

    proprio = out.get(PROPRIO)
    proprio[:, TCP_SLICE] = proprio[:, TCP_SLICE] + delta.to(proprio.dtype)
    tcp_pose[:, :3] = tcp_pose[:, :3] + delta
    out.set(TCP_POSE, tcp_pose.to(out.get(TCP_POSE).dtype))
    label = expert(out.select(*expert.in_keys).clone()).get("action")
    chunk, mask = out.get("action_chunk"), out.get("chunk_mask")
    chunk[chosen, 0] = label[chosen].to(chunk.dtype)
    mask[chosen, 1:] = False
    if "target_offset" in out.keys():
        offset = out.get("target_offset")
        out.set("target_offset", (offset - (delta / UNIT).repeat(1, 2).to(offset.dtype)).clamp(-CLIP, CLIP))
    return out
