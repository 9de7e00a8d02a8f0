"""``MemoryWriter``: the write stream of UMA (paper stage 4, (i)-(v)).

From the soft correspondence A_match [B, N_o, N] of the last cross-attention:

(i)   evidence w_k = sum_j A_jk
(ii)  soft-aggregated observation; the position update uses the centroid-offset form of DESIGN
      section 5 (each memory object moves rigidly by the matched displacement of its centroid),
      or eq. (update) literally with ``MemoryConfig.literal_update``, or from the observed surface
      with ``MemoryConfig.displacement="surface"`` (``ops.surface_displacement``, beyond the paper)
(iii) eta_k = sigma(MLP_eta([h~_k; w_k; PE_T^rel(t_m, t)]))  (``MemoryConfig.eta_mode="mlp"``, the
      paper's "MLP-modulated eta"), or, for the ablation ladder, eta_k = sigma(a log(w_k + eps) + b)
      with learnable scalars a, b (``eta_mode="evidence"``, the paper's "learned eta" row: the gate
      sees the evidence and nothing else), or a constant (``fixed_eta``, the passive row; it
      overrides both)
(iv)  e_k <- sigma(logit(e_k) + gamma log(w_k + eps)), learnable gamma; prune e_k < theta_e
      (``MemoryConfig.soft_existence=False``, the ladder's rows below "+ soft existence
      management": no update, existence stays at its inserted value, so evidence prunes nothing;
      non-finite slots are still freed and insertion still respects the cap)
(v)   p_new_j = sigma(MLP_ins(q_j^obs,(L)) - lambda * score_j), learnable lambda; live Gaussians of
      tokens with p_new > 0.5 are inserted (straight-through: inserted existence carries p_new's
      gradient, so the loss reaches the insertion head).
      With ``MemoryConfig.insert_rule="novel"`` the geometric write's novelty test decides instead
      (``insert_novel``; beyond the paper, a diagnostic: which part of a learned write fails).

Beyond the paper (see DESIGN section 5): w_k is a share of softmax mass spread over all the
Gaussians of a matched object, so log(w_k) is strongly negative even for well-matched entries
of large objects. The evidence fed to the existence update is w_k times the size of k's memory
object, the object's total matched mass, which is ~1 when one observation token covers it
(existence unchanged), > 1 when several do and ~0 when none does, whatever the object's size.
``score_j`` is the total matched mass of token j (``insert_score="mass"``), the paper's
max_k A_jk scaled by the live count (``"max"``), or the share of token j's live Gaussians the memory
already holds (``"coverage"``, ``ops.token_coverage``): A_match's rows are softmaxes over the memory,
so a token's matched mass is ~1 whenever the memory holds anything, new surface or not (session 40),
while the held share is ~0 for a new surface and ~1 for a held one; at initialisation (bias 2,
lambda 4) it inserts a token the memory lacks and skips one it holds. The evidence-only gate reads
the same size-normalised evidence, for the same reason: with raw w_k the gate of a fully matched Gaussian
would depend on how many Gaussians its object has.

With ``MemoryConfig.carve_learned`` (beyond the paper) the slots a view contradicts also fade after (iv),
as the geometric write's do: the soft match keeps a moved body's stale copy alive with some other token's
mass, while the views see the table through it.
With ``MemoryConfig.visibility_gate`` (beyond the paper) eta_k is zero where no view can observe slot k
(``visible_slots``): the soft match gives a hidden body's copies to some visible token all the same
(the gripper's, which carries its own body away), and an update there drags what nobody saw move.

Also beyond the paper, ``MemoryConfig.write_rule="geometric"`` replaces (i)-(v) with a write that has
nothing learned, as a reference for the learned ones (``MemoryWriter.geometric_write``): insert the
live Gaussians the memory lacks (``ops.novel_live``), fade the slots a view sees through or sees in
another colour (:func:`contradicted_slots`: free-space carving as in occupancy mapping), move nothing.

An observation without any object token (every pixel no-hit: all depth NaN/0/inf) carries no
evidence, so the write is skipped for that batch element (memory unchanged, inserted = pruned =
0); the paper's update would read w = 0 as "everything vanished" and prune the whole memory
after one blank frame.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from gm_rl.config import MemoryConfig, check_choice
from gm_rl.memory import ops

EPS = 1e-6  # the paper's epsilon


def _project(mean, depth, intrinsics, cam2world, pixels: bool = False):
    """Each slot in each view: (inside [B,V,N] bool: in front of the camera and inside the image,
    z [B,V,N] metres along the optical axis, observed [B,V,N]: the depth image at its pixel; with
    ``pixels``, also that pixel's flat index [B,V,N] into H*W)."""
    depth, intrinsics, cam2world = (x.to(mean.dtype) for x in (depth, intrinsics, cam2world))
    b, v, h, w = depth.shape
    world2cam = torch.linalg.inv(cam2world)  # [B,V,4,4]
    cam = (world2cam[:, :, None, :3, :3] @ mean[:, None, :, :, None]).squeeze(-1) + world2cam[:, :, None, :3, 3]
    z = cam[..., 2]
    uvw = (intrinsics[:, :, None] @ cam.unsqueeze(-1)).squeeze(-1)
    u = (uvw[..., 0] / z.clamp(min=1e-6)).floor().long()
    r = (uvw[..., 1] / z.clamp(min=1e-6)).floor().long()
    inside = (z > 1e-3) & (u >= 0) & (u < w) & (r >= 0) & (r < h)
    flat = (r.clamp(0, h - 1) * w + u.clamp(0, w - 1))
    observed = depth.reshape(b, v, -1).gather(2, flat)
    return (inside, z, observed, flat) if pixels else (inside, z, observed)


def carve(existence: torch.Tensor, contradicted: torch.Tensor, decay: float) -> torch.Tensor:
    """Free-space carving of existence: [B,N] times ``decay`` where ``contradicted`` [B,N] holds."""
    return torch.where(contradicted, existence * decay, existence)


def visible_slots(mean, valid, depth, intrinsics, cam2world, margin: float = 0.03) -> torch.Tensor:
    """Which memory Gaussians an observation could have seen: projected inside some view, in front
    of the camera, and not behind the observed surface (depth + margin).

    mean [B,N,3] metres world; valid [B,N]; depth [B,V,H,W] metres; intrinsics [B,V,3,3];
    cam2world [B,V,4,4] (OpenCV) -> [B,N] bool.

    Depth 0 or inf is "no hit" (nothing occludes the Gaussian there: visible); NaN is "unknown"
    (the pixel saw nothing that can be trusted: not visible, so existence is left alone).
    Float64 cameras or depth are cast to ``mean``'s dtype.
    """
    inside, z, observed = _project(mean, depth, intrinsics, cam2world)
    in_front = (observed <= 0) | (z <= observed + margin)  # no hit: nothing occludes it
    return (inside & in_front & ~torch.isnan(observed)).any(1) & valid


def contradicted_slots(mean, color, valid, depth, rgb, intrinsics, cam2world, margin: float = 0.015,
                       colour_tol: float = 0.2) -> torch.Tensor:
    """Which memory Gaussians some view contradicts: it sees through them (the surface observed at
    their pixel lies more than ``margin`` behind them, or nothing is hit: free-space carving, as
    occupancy mappers do along each ray), or it sees a surface of another colour where they lie
    (within ``margin``, rgb farther than ``colour_tol``: the cube lifted off the table leaves the
    table there). A slot behind the observed surface (the cube under a lid) is not contradicted;
    NaN depth contradicts nothing.

    mean [B,N,3] metres world; color [B,N,3] in [0,1]; valid [B,N]; depth [B,V,H,W] metres; rgb
    [B,V,H,W,3] uint8; intrinsics [B,V,3,3]; cam2world [B,V,4,4] (OpenCV) -> [B,N] bool."""
    inside, z, observed, flat = _project(mean, depth, intrinsics, cam2world, pixels=True)
    b, v = depth.shape[:2]
    seen = rgb.reshape(b, v, -1, 3).gather(2, flat.unsqueeze(-1).expand(-1, -1, -1, 3)).to(color.dtype) / 255.0
    beyond = (observed <= 0) | torch.isinf(observed) | (observed > z + margin)
    recoloured = ((observed - z).abs() <= margin) & ((seen - color.unsqueeze(1)).norm(dim=-1) > colour_tol)
    return (inside & (beyond | recoloured) & ~torch.isnan(observed)).any(1) & valid


class MemoryWriter(nn.Module):
    """Apply one write to the memory; see the module docstring for the equations."""

    def __init__(self, mem: MemoryConfig, obs_dim: int, time_dim: int, eta_hidden: int):
        super().__init__()
        check_choice("memory.eta_mode", mem.eta_mode)
        check_choice("memory.displacement", mem.displacement)
        check_choice("memory.write_rule", mem.write_rule)
        check_choice("memory.insert_rule", mem.insert_rule)
        check_choice("memory.insert_score", mem.insert_score)
        self.mem = mem
        self.mlp_eta = nn.Sequential(
            nn.Linear(obs_dim + 1 + time_dim, eta_hidden), nn.ReLU(),
            nn.Linear(eta_hidden, eta_hidden), nn.ReLU(), nn.Linear(eta_hidden, 1),
        )
        self.mlp_ins = nn.Sequential(nn.Linear(obs_dim, eta_hidden), nn.ReLU(), nn.Linear(eta_hidden, 1))
        with torch.no_grad():
            self.mlp_eta[-1].bias.fill_(-2.0)  # start by mostly preserving the memory
            self.mlp_ins[-1].bias.fill_(2.0)  # and by inserting what nothing matches
        self.gamma = nn.Parameter(torch.tensor(0.5))
        self.lam = nn.Parameter(torch.tensor(4.0))
        self.eta_a = self.eta_b = None
        if mem.eta_mode == "evidence":
            # eta = sigma(a log(w + eps) + b): b = -2 starts a fully matched object (w = 1) at the
            # MLP gate's initial eta (sigma(-2) ~ 0.12), a = 1 makes eta ~ w e^b for weak evidence
            self.eta_a = nn.Parameter(torch.tensor(1.0))
            self.eta_b = nn.Parameter(torch.tensor(-2.0))

    def gate(self, h_obs, w, time_features, evidence=None) -> torch.Tensor:
        """eta [B,N] in (0,1) from h~ [B,N,d], w [B,N], PE_T^rel [B,N,2N_T] (``eta_mode="mlp"``) or
        from ``evidence`` [B,N] alone (``eta_mode="evidence"``; default: ``w``)."""
        if self.mem.fixed_eta is not None:
            return torch.full_like(w, float(self.mem.fixed_eta))
        if self.mem.eta_mode == "evidence":
            evidence = w if evidence is None else evidence
            return torch.sigmoid(self.eta_a * torch.log(evidence + EPS) + self.eta_b)
        return torch.sigmoid(self.mlp_eta(torch.cat([h_obs, w.unsqueeze(-1), time_features], -1)).squeeze(-1))

    def forward(
        self,
        memory: TensorDictBase,
        match: torch.Tensor,
        q_obs: torch.Tensor,
        obs_mask: torch.Tensor,
        obs_centroid: torch.Tensor,
        live: TensorDictBase,
        time_features: torch.Tensor,
        t: torch.Tensor,
        subtask: torch.Tensor,
        write: torch.Tensor,
        visible: torch.Tensor | None = None,
        contradicted: torch.Tensor | None = None,
    ):
        """One write.

        memory: [B] TensorDict of [B,N,...]; match: [B,N_o,N]; q_obs: [B,N_o,d]; obs_mask [B,N_o];
        obs_centroid [B,N_o,3]; live: [B] TensorDict of the M live Gaussians (``group`` [B,M]);
        time_features [B,N,2N_T]; t, subtask: int64 [B]; write: bool [B] (False: memory unchanged;
        also forced False where obs_mask holds no token);
        visible: optional [B,N] (visibility-aware existence and the visibility gate; with
        ``write_rule="geometric"`` the slots a view contradicts instead, :func:`contradicted_slots`);
        contradicted: optional [B,N] (``MemoryConfig.carve_learned``: :func:`contradicted_slots`).
        Returns (new memory, stats dict with eta [B,N], p_new [B,N_o], inserted [B], pruned [B] and
        displacement [B,N,3] metres: the step d_k each slot would take at eta = 1, the proposal that
        ``losses.proposal_loss`` scores).
        """
        if self.mem.write_rule == "geometric":
            return self.geometric_write(memory, live, obs_mask, t, subtask, write, visible)
        valid = memory.get("valid")
        w = ops.match_evidence(match)
        h_obs = ops.soft_aggregate(match, q_obs)
        evidence = w * object_sizes_of_slots(memory)  # the object's matched mass (module docstring)
        eta = self.gate(h_obs, w, time_features, evidence) * valid
        if self.mem.visibility_gate:  # no view observes the slot: no evidence of where it went (module docstring)
            if visible is None:
                raise ValueError("MemoryConfig.visibility_gate needs visible [B,N] (GaussianMemory passes visible_slots)")
            eta = eta * visible

        if self.mem.displacement == "surface":
            token = torch.where(live.get("valid"), live.get("group"), torch.full_like(live.get("group"), -1))
            disp = ops.surface_displacement(match, live.get("mean"), token, memory.get("mean"), ops.object_groups(memory)[0])
        else:
            anchor = memory.get("mean") if self.mem.literal_update else ops.object_centroid_of_slots(memory)
            disp = ops.soft_displacement(match, obs_centroid, anchor, literal=self.mem.literal_update)
        updated = ops.update_positions(memory, disp, eta, t)
        if self.mem.soft_existence:
            existence = ops.update_existence(
                updated.get("existence"), evidence, self.gamma,
                visibility_mask=visible if self.mem.visibility_aware else None, valid=valid,
            )
            updated.set("existence", existence)
        if self.mem.carve_learned:
            if contradicted is None:
                raise ValueError("MemoryConfig.carve_learned needs contradicted [B,N] (GaussianMemory passes contradicted_slots)")
            updated.set("existence", carve(updated.get("existence"), contradicted, self.mem.carve_decay))
        # without soft existence, prune only frees corrupted (non-finite) slots: existence is unchanged
        updated, pruned = ops.prune(updated, self.mem.existence_threshold)

        if self.mem.insert_rule == "novel":  # the novelty test decides (no gradient reaches the insertion head)
            updated, inserted, p_new = self.insert_novel(updated, live, obs_mask, t, subtask)
        else:
            if self.mem.insert_score == "mass":
                score = match.sum(-1)
            elif self.mem.insert_score == "max":
                score = match.amax(-1) * valid.sum(-1, keepdim=True).clamp(min=1).float()
            else:  # held by the memory this write leaves, after its prune
                score = ops.token_coverage(live, updated, q_obs.shape[1], self.mem.novelty_radius, self.mem.novelty_colour)
            p_new = torch.sigmoid(self.mlp_ins(q_obs).squeeze(-1) - self.lam * score) * obs_mask
            updated, inserted = self.insert_live(updated, live, p_new, t, subtask)

        return self._commit(memory, updated, write, obs_mask, eta, p_new, disp, inserted, pruned)

    @staticmethod
    def _commit(memory, updated, write, obs_mask, eta, p_new, disp, inserted, pruned):
        """(the memory after the write where ``write`` holds, else unchanged; the stats dict)."""
        write = write & obs_mask.any(-1)  # a blank frame is no evidence (module docstring)
        out = ops.where_batch(write, updated, memory)
        zero = torch.zeros_like(inserted)
        stats = dict(
            eta=eta,
            p_new=p_new,
            displacement=disp,
            inserted=torch.where(write, inserted, zero),
            pruned=torch.where(write, pruned, zero),
        )
        return out, stats

    def geometric_write(self, memory, live, obs_mask, t, subtask, write, contradicted):
        """``MemoryConfig.write_rule="geometric"``: a mapping baseline with nothing learned. Slots some
        view contradicts (``contradicted`` [B,N], :func:`contradicted_slots`) lose existence by the
        factor ``carve_decay`` and are pruned below theta_e; then the live Gaussians the memory lacks
        (``ops.novel_live``) are inserted. No slot moves (eta = 0): a moved body is re-inserted where it
        is seen and its old copy fades once the cameras see through it, while a body hidden behind an
        observed surface keeps its copy. p_new [B,N_o] is the share of each token's Gaussians inserted."""
        mem = self.mem
        if contradicted is None:
            raise ValueError("MemoryConfig.write_rule='geometric' needs the views (GaussianMemory passes the contradicted slots)")
        existence = memory.get("existence")
        carved = memory.clone(False)
        carved.set("existence", carve(existence, contradicted, mem.carve_decay))
        carved, pruned = ops.prune(carved, mem.existence_threshold)
        updated, inserted, p_new = self.insert_novel(carved, live, obs_mask, t, subtask)
        eta = torch.zeros_like(existence)
        disp = torch.zeros_like(memory.get("mean"))
        return self._commit(memory, updated, write, obs_mask, eta, p_new, disp, inserted, pruned)

    def insert_novel(self, memory, live, obs_mask, t, subtask):
        """Insert the live Gaussians the memory lacks (``ops.novel_live``) at ``init_existence``: the
        geometric write's insertion, and the learned write's with ``insert_rule="novel"``. Returns
        (memory, inserted [B], p_new [B,N_o]: the share of each token's Gaussians inserted)."""
        mem = self.mem
        group = live.get("group")
        candidate = live.get("valid") & (group >= 0)
        novel = ops.novel_live(live.get("mean"), live.get("color"), candidate, memory, mem.novelty_radius, mem.novelty_colour)
        new = live.select("mean", "log_scale", "quat", "opacity", "color", "feature").clone(False)
        new.set("object_id", group)
        new.set("mask", novel)
        existence = memory.get("existence")
        new.set("existence", torch.full(group.shape, mem.init_existence, dtype=existence.dtype, device=existence.device))
        if ("label", "body_id") in live.keys(True):
            new.set("label", live.get("label"))
        updated, inserted = ops.insert(memory, new, t, subtask, init_existence=mem.init_existence)
        share, size = ops.token_share(torch.where(candidate, group, -1), novel, obs_mask.shape[-1])
        return updated, inserted, share / size.clamp(min=1) * obs_mask

    def insert_live(self, memory, live, p_new, t, subtask):
        """Insert live Gaussians of tokens with p_new > 0.5 (straight-through existence)."""
        group = live.get("group")
        token_p = p_new.gather(1, group.clamp(min=0))  # [B, M]
        hard = (token_p > 0.5).to(token_p.dtype)
        mask = live.get("valid") & (group >= 0) & hard.bool()
        new = live.select("mean", "log_scale", "quat", "opacity", "color", "feature").clone(False)
        new.set("object_id", group)
        new.set("mask", mask)
        new.set("existence", self.mem.init_existence * (hard + token_p - token_p.detach()))
        if ("label", "body_id") in live.keys(True):
            new.set("label", live.get("label"))
        return ops.insert(memory, new, t, subtask, init_existence=self.mem.init_existence)


def object_sizes_of_slots(memory: TensorDictBase) -> torch.Tensor:
    """Number of live Gaussians in each slot's memory object: [B, N] float (0 for free slots)."""
    group, _ = ops.object_groups(memory)
    n = group.shape[-1]
    counts = torch.zeros(group.shape[:-1] + (n + 1,), device=group.device).scatter_add_(
        -1, group + 1, torch.ones_like(group, dtype=torch.float)
    )
    return counts.gather(-1, group + 1) * (group >= 0)
