"""Dataclass configs with two presets: ``"tiny"`` (CPU default) and ``"paper"`` (the paper's sizes).

Paper sizes (section "Implementation"): M = 8192 live Gaussians, N_o ~ 20 object tokens, K = 64
readout queries, L = 6 UMA layers, d = 768, memory cap 32768, MLP_eta 2 x 256 (ReLU).

The rows of the paper's ablation table (LIBERO Long-10) are config switches (the ladder is
cumulative: each "Passive -> Active" row adds one component to the row above it):

=====================================================  ==============================================
row                                                     overrides
=====================================================  ==============================================
no memory                                               ``policy.memory=False``
+ 3D Gaussian memory (fixed eta = 0.3)                  ``memory.fixed_eta=0.3 memory.soft_existence=False``
+ learned eta (from the evidence w_k)                   ``memory.eta_mode=evidence memory.soft_existence=False``
+ MLP-modulated eta                                     ``memory.soft_existence=False``
+ soft existence management (full model)                (defaults)
decoupled read/write (separate match + Q-Former)        ``uma.readout=decoupled``
2D token memory instead of 3D Gaussians (MemoryVLA)     ``policy.memory_type=token2d`` (+ ``memory.token_consolidation=merge``)
2 views / memory capacity                               recipe ``--cameras two_view`` / ``memory.capacity=N``
=====================================================  ==============================================

Beyond the table: ``memory.write_rule=geometric`` writes the memory with nothing learned (a mapping
reference for the learned write streams; ``MemoryWriter.geometric_write``).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field, fields, is_dataclass

from gm_rl.memory.state import MemorySpec


@dataclass
class MemoryConfig:
    """The Gaussian memory: what ``make_env(..., memory=cfg)`` takes."""

    capacity: int = 4096  # N: fixed number of slots (the cap)
    feature_dim: int = 16  # F: width of h_i
    workspace_low: tuple = (-0.7, -0.6, -0.05)  # metres, world frame: PE_3D normalisation box
    workspace_high: tuple = (0.5, 0.6, 0.75)
    pe_bands: int = 6  # PE_3D Fourier bands
    t_max: int = 600  # T_max of PE_T: the longest episode (steps)
    time_bands: int = 8  # N_T
    existence_threshold: float = 0.1  # theta_e: prune below
    init_existence: float = 0.9  # existence of freshly inserted Gaussians
    visibility_aware: bool = False  # decay existence only where a slot is observable (DESIGN section 5)
    visibility_margin: float = 0.03  # metres, visibility_aware: a slot up to this far behind the observed surface counts as observable
    visibility_gate: bool = False  # beyond the paper: the learned write moves only the slots some view can observe
    #   (eta_k * visible_k, the same test and margin): a body no view sees (the cube under its lid) keeps its place
    fixed_eta: float | None = None  # passive memory ablation: a constant gate (overrides eta_mode)
    eta_mode: str = "mlp"  # "mlp": sigma(MLP_eta([h~; w; PE_T])) | "evidence": sigma(a log(w + eps) + b)
    #   (the evidence gate reads w as the existence update does: times the slot's object size, MemoryWriter)
    soft_existence: bool = True  # False: no existence update (iv), no log(e) attention bias (ablation)
    literal_update: bool = False  # eq. (update) applied to each Gaussian instead of the centroid form
    displacement: str = "centroid"  # "centroid": DESIGN section 5's centroid offset | "surface": nearest-neighbour
    #   offsets of the observed Gaussians (ops.surface_displacement: a partly hidden static body stays put)
    insert_score: str = "mass"  # score_j of the insertion (v): "mass": total matched attention mass; "max": paper's
    #   max_k A_jk | "coverage": the share of token j's live Gaussians the memory holds (ops.token_coverage;
    #   beyond the paper: a softmax row's mass is ~1 for every token once the memory holds anything, session 40)
    write_rule: str = "learned"  # "learned": the paper's write stream (i)-(v) | "geometric": no learned write, a
    #   mapping baseline: insert the live Gaussians the memory lacks, fade the slots a view sees through or recoloured
    insert_rule: str = "learned"  # learned write's insertion (v): "learned": p_new of the insertion head | "novel":
    #   the geometric write's novelty test (ops.novel_live), the rest of the write learned (diagnostic, beyond the paper)
    novelty_radius: float = 0.03  # metres, geometric / novel insertion: a live Gaussian is new without a memory one this close...
    novelty_colour: float = 0.2  # ...whose rgb is within this distance
    carve_margin: float = 0.015  # metres, geometric: a view that sees a surface this far behind a slot, or one of
    #   another colour this close to it, contradicts the slot (modules.memory_writer.contradicted_slots)
    carve_decay: float = 0.25  # geometric: existence factor of a contradicted slot in a step (0.9 -> pruned in 2)
    carve_learned: bool = False  # beyond the paper, learned write: after the existence update (iv) the slots a view
    #   contradicts fade by carve_decay too (the geometric write's free-space carving: a moved body's stale copy goes)
    match_sigma: float | None = 0.1  # metres, init of UMA's learnable geometric matching prior (None: off)
    tcp_relative: bool = True  # tokens also encode their position relative to the TCP (last 7 proprio entries)
    label: bool = True  # carry ground-truth body labels for losses and metrics
    ghost_capacity: int = 0  # G: entries of the ghost bank, what the write retired per object (0: none;
    #   gm_rl.memory.ghosts: GM-PutBack-v1's put-back goal is where the cube's first copy was)
    ghost_min_chroma: float = 0.1  # only Gaussians this colourful (rgb max - min) enter the ghost bank
    token_bank: int = 64  # S: slots of the 2D token memory (policy.memory_type="token2d")
    token_consolidation: str = "fifo"  # token bank when full: "fifo" (drop the oldest) | "merge" (MemoryVLA)

    def spec(self) -> MemorySpec:
        return MemorySpec(capacity=self.capacity, feature_dim=self.feature_dim, label=self.label, ghosts=self.ghost_capacity)


@dataclass
class EncoderConfig:
    """Pixel-aligned FF-3DGS substitute (DESIGN section 5)."""

    live_gaussians: int = 1024  # M
    max_objects: int = 12  # N_o: token budget (segments beyond it are dropped, largest kept)
    hidden: int = 32  # CNN width
    max_depth_residual: float = 0.02  # metres, bound of the learned depth correction
    grouping: str = "segmentation"  # or "cluster" (no simulator segmentation)
    cluster_iters: int = 5
    frozen: bool = False


@dataclass
class UMAConfig:
    dim: int = 64  # d
    heads: int = 4  # H
    layers: int = 2  # L
    num_read: int = 8  # K readout queries
    ffn_mult: int = 2
    eta_hidden: int = 64  # MLP_eta hidden width (2 layers, ReLU)
    text_dim: int = 384  # TextEnc output (MiniLM)
    llm_dim: int = 64  # d_LLM of Z_mem
    readout: str = "unified"  # "unified" (UMA) | "decoupled" (separate matching + Q-Former readout, ablation)


@dataclass
class PolicyConfig:
    """Everything after UMA: 2D tokens, proprio, backbone, action and completion heads, losses."""

    memory: bool = True  # False: the "w/o memory" baseline (no Z_mem; same backbone and heads)
    memory_type: str = "gaussian"  # "gaussian" (3D Gaussian memory) | "token2d" (MemoryVLA-style 2D token bank)
    visual: str = "cnn"  # VisualTokenizer backend: "cnn" | "dinov2" | "siglip" (transformers configs/local weights) | "none" (None)
    visual_path: str | None = None  # local folder of a DINOv2 / SigLIP vision tower
    visual_grid: int = 2  # cnn: tokens per view = grid x grid
    visual_hidden: int = 32
    backbone: str = "transformer"  # "transformer" (trained from scratch) | "hf" (local causal LM + LoRA)
    backbone_path: str | None = None  # local Hugging Face causal LM folder (None with "hf": a tiny random Llama)
    backbone_layers: int = 2
    backbone_heads: int = 4
    lora_rank: int = 8
    text_path: str | None = None  # local text-encoder folder (CLIP or any HF text model); None: MiniLM
    horizon: int = 8  # H: action chunk length
    action_dim: int = 7
    head_hidden: int = 256
    diffusion_steps: int = 100  # DDPM training steps (squaredcos_cap_v2)
    inference_steps: int = 10  # DDIM steps at inference
    noise_samples: int = 4  # diffusion-loss noise draws per training context
    diffusion_prediction: str = "sample"  # the denoiser predicts the clean chunk ("sample") or the noise ("epsilon")
    write_every: int = 1  # k: write the memory every k steps and at completion events
    completion_source: str = "predicted"  # memory writes at "predicted" (the completion head) | "env" (ground-truth) events
    subtask_source: str = "predicted"  # tau: "predicted" (SubtaskTracker, advanced by the head) | "env" (("task","subtask"))
    completion_confirm: int = 1  # beyond the paper: consecutive steps the completion head must fire before tau advances (1: its rising edge; SubtaskTracker)
    completion_threshold: float = 0.5  # a predicted completion is the head's probability above this (paper: the binary signal, 0.5; SubtaskTracker)
    lambda_complete: float = 1.0  # paper: lambda_c = 1.0, lambda_t = 0.1, lambda_u = 0.5
    lambda_temporal: float = 0.1
    lambda_update: float = 0.5
    lambda_target: float = 1.0  # beyond the paper: L_target, the grounding auxiliary (0: no head)
    target_head: str = "pointer"  # "pointer": TargetPointer over object tokens | "mlp": TargetHead on the context
    # (with memory_type="token2d" the pointer's object tokens still come from the frozen Gaussian encoder)
    pointer_relation: bool = False  # the object pointer's keys also see each token's distance to the chosen goal
    pointer_goal_looks: bool = False  # the goal pointer's keys also see the tokens' looks (a marker named by colour)
    pointer_goal_token_dropout: float = 0.0  # with pointer_goal_looks: share of training samples whose goal keys lose the UMA-token term (TargetPointer)
    pointer_goal_dropout_aux: bool = False  # with the dropout and the goal label: the looks-only goal only feeds an auxiliary CE weighted by it (where target_head.looks_apart), all samples act on the full goal
    pointer_goal_colour: bool = False  # the goal logits also match each token's colour to one predicted from the instruction (TargetPointer)
    pointer_goal_memory: bool = False  # with pointer_goal_colour: the goal logits also see whether the memory under each token holds a colour predicted from the instruction (TargetPointer)
    pointer_goal_memory_sharpness: float = 5.0  # memory_colour_cue's colour sharpness (per squared rgb distance); 20 keeps the lids' own grey out of the cube's cue
    lambda_goal_memory_colour: float = 0.0  # beyond the paper: MSE of the cue's colour on the palette colour of the cube the instruction names (target_head.named_colour)
    completion_cues: bool = False  # beyond the paper: the completion head also reads the pointer's offsets, fingers, instruction, tau (CompletionHead)
    pointer_goal_label: bool = False  # the goal pointer is also told its token (target_head.goal_slot), as the object pointer is
    action_prior: str = "none"  # "pointer": the diffusion head refines PointerActionPrior's action (needs the pointer)
    residual: bool = True  # action_prior="pointer": sample the diffusion residual (False: act with the prior alone)
    prior_gripper: str = "regress"  # beyond the paper: "classify": the prior's gripper is a logit (BCE on open vs closed) acting +-1 (action_prior.gripper_action)
    prior_form: str = "linear"  # beyond the paper: "primitives": the prior's position mixes the experts' funnel primitives on the offsets (action_prior.primitive_actions)
    prior_teacher_offsets: bool = False  # beyond the paper: the prior trains on the labelled offsets ("target_offset"), acts on the pointer's (PointerActionPrior)
    prior_context: str = "backbone"  # the prior reads "backbone" (the backbone's context) | "state" (Z_S, instruction, tau: StateActionPrior)
    pointer_hue: bool = False  # the object pointer's keys also see each token's hue (yellow vs orange under shading)
    pointer_hard: bool = False  # at inference the pointer takes its highest-scoring token instead of the softmax mix
    pointer_object_colour: bool = False  # beyond the paper: the object logits also match each token's colour to one predicted from the standardised instruction (TargetPointer; needs pointer_goal_colour)
    lambda_object_colour: float = 1.0  # weight of that colour match's own cross-entropy on the object's token (pointer_object_colour)
    pointer_filter: float = 0.0  # beyond the paper: at inference each pointer's logits gain this times its previous step's log-probabilities, tokens matched by position, within a sub-task (TargetPointer; 0: off)
    pointer_filter_radius: float = 0.04  # metres: how near a token's centroid must lie to last step's token to inherit its belief
    pointer_ghosts: bool = False  # beyond the paper: the memory's ghost bank entries of a vanished colour are goal candidates too (TargetPointer; needs memory.ghost_capacity > 0)
    lambda_prior: float = 1.0  # weight of the prior's regression on the expert's next action (action_prior="pointer")
    lambda_insert: float = 0.0  # beyond the paper: BCE of p_new on which tokens the memory lacks (losses.insertion_labels)
    insert_weight: str = "token"  # L_insert's weights: "token" (each token alike) | "gaussian" (by its live Gaussians:
    #   what a wrong decision costs the memory; unweighted, the table, one token of ~250 Gaussians, was inserted each step)
    #   | "balanced" (by live Gaussians, the tokens to insert then weighing as much in all as those not to, per step)
    insert_robot_label: bool = False  # L_insert labels the robot's tokens "do not insert" (default: they carry no label)
    lambda_exist: float = 0.0  # beyond the paper: BCE of existence on whether a memory Gaussian is still on its body (losses.existence_loss)
    lambda_propose: float = 0.0  # beyond the paper: L_update on the write's eta = 1 proposal, bodies in view (losses.proposal_loss)
    relevance_weight: float = 5.0  # L_update weight of task-relevant (moved) bodies over static ones
    stale_subtask_share: float = 0.0  # beyond the paper: share of a single-step batch re-run with tau one behind, the completion head taught to fire (bc.stale_subtask_steps)
    stale_subtask_window: int = 25  # those steps come from the first N steps after the previous sub-task's completion


@dataclass
class Config:
    name: str = "tiny"
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    uma: UMAConfig = field(default_factory=UMAConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)

    def replace(self, **overrides) -> "Config":
        """A copy with dotted overrides, e.g. ``cfg.replace(**{"memory.capacity": 2048})``."""
        out = copy.deepcopy(self)
        for dotted, value in overrides.items():
            target, *path = dotted.split(".")
            obj = out
            for part in [target, *path][:-1]:
                obj = getattr(obj, part)
            last = [target, *path][-1]
            if not hasattr(obj, last):
                raise KeyError(f"unknown config field {dotted!r}")
            setattr(obj, last, value)
        return out


def _paper() -> Config:
    return Config(
        name="paper",
        memory=MemoryConfig(capacity=32768, feature_dim=32, t_max=1000, time_bands=10),
        encoder=EncoderConfig(live_gaussians=8192, max_objects=20, hidden=64),
        uma=UMAConfig(dim=768, heads=12, layers=6, num_read=64, ffn_mult=4, eta_hidden=256, llm_dim=4096),
        # Prismatic Llama-2-7B + DINOv2 / SigLIP: give local weights (backbone_path, visual_path)
        policy=PolicyConfig(visual="dinov2", backbone="hf", backbone_heads=32, horizon=16, head_hidden=1024, lora_rank=32),
    )


PRESETS = {"tiny": Config, "paper": _paper}

# The ablation switches with a fixed set of values (paper, Table "Ablation study"); modules check
# their own through ``check_choice`` when they are built, ``check_variants`` checks them all at once.
CHOICES = {
    "memory.eta_mode": ("mlp", "evidence"),
    "memory.displacement": ("centroid", "surface"),
    "memory.write_rule": ("learned", "geometric"),
    "memory.insert_rule": ("learned", "novel"),
    "memory.insert_score": ("mass", "max", "coverage"),
    "memory.token_consolidation": ("fifo", "merge"),
    "uma.readout": ("unified", "decoupled"),
    "policy.memory_type": ("gaussian", "token2d"),
    "policy.insert_weight": ("token", "gaussian", "balanced"),
    "policy.action_prior": ("none", "pointer"),
    "policy.prior_gripper": ("regress", "classify"),
    "policy.prior_form": ("linear", "primitives"),
}
_SECTION_CLASS = {"memory": "MemoryConfig", "uma": "UMAConfig", "policy": "PolicyConfig"}


def check_choice(field_name: str, value) -> None:
    """Raise ``ValueError`` naming the field (``"memory.eta_mode"`` -> ``MemoryConfig.eta_mode``) and
    its allowed values when ``value`` is not one of ``CHOICES[field_name]``."""
    allowed = CHOICES[field_name]
    if value not in allowed:
        section, name = field_name.split(".")
        raise ValueError(f"{_SECTION_CLASS[section]}.{name} must be one of {list(allowed)}, got {value!r}")


def check_variants(cfg: "Config") -> None:
    """Check every switch of ``CHOICES`` in ``cfg`` (``make_policy`` calls it)."""
    for dotted in CHOICES:
        section, name = dotted.split(".")
        check_choice(dotted, getattr(getattr(cfg, section), name))


def get_config(name: str = "tiny") -> Config:
    """A fresh config of preset ``name`` (``"tiny"`` or ``"paper"``)."""
    if name not in PRESETS:
        raise KeyError(f"unknown config preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]()


def as_dict(cfg) -> dict:
    """Nested plain dict of a config (for logging)."""
    if is_dataclass(cfg):
        return {f.name: as_dict(getattr(cfg, f.name)) for f in fields(cfg)}
    return cfg


LEGACY = {("memory", "tcp_relative"): False, ("policy", "lambda_target"): 0.0, ("policy", "target_head"): "mlp",
          ("policy", "action_prior"): "none"}
"""Fields added after checkpoints were already written, with the value that reproduces a stored config
that lacks them: it was trained before the field existed (e.g. without the TargetHead)."""


def config_from_dict(data: dict) -> Config:
    """Inverse of ``as_dict`` (e.g. a config stored in a checkpoint); unknown fields are refused and
    fields the stored config predates take their ``LEGACY`` value."""
    cfg = Config()
    for (section, key), value in LEGACY.items():
        if section in data and key not in data[section]:
            setattr(getattr(cfg, section), key, value)
    for section, values in data.items():
        if section == "name":
            cfg.name = values
            continue
        if not hasattr(cfg, section):
            raise KeyError(f"unknown config section {section!r}")
        target = getattr(cfg, section)
        for key, value in values.items():
            if not hasattr(target, key):
                raise KeyError(f"unknown config field {section}.{key}")
            setattr(target, key, tuple(value) if isinstance(getattr(target, key), tuple) else value)
    return cfg


def config_changes(stored: dict, current: dict) -> dict:
    """{"section.field": (stored, current)} where a checkpoint's config (``as_dict`` form) differs
    from this run's; fields the stored config predates count only if they change the model (``LEGACY``)."""
    stored = as_dict(config_from_dict(stored))  # fills the fields it predates with their legacy values
    return {f"{section}.{k}": (v, current[section].get(k)) for section, fields in stored.items()
            if isinstance(fields, dict) for k, v in fields.items() if current[section].get(k) != v}


def parse_value(text: str):
    """A command-line value: int, float, true/false/none, else the string."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)


def apply_overrides(cfg: Config, items: list) -> Config:
    """``cfg`` with ``["section.field=value", ...]`` applied (``--set`` flags of the recipes)."""
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"a config override is section.field=value, got {item!r}")
        cfg = cfg.replace(**{key: parse_value(value)})
    return cfg
