"""``make_policy``: the GaussMemory policy as one ``TensorDictSequential`` (DESIGN sections 1 and 3).

Order (each a TensorDictModule reading and writing named keys):

    GaussianEncoder (FF-3DGS, frozen)  obs -> ("live", ...), ("objects", ...)
    [GaussianLabeler]                  privileged -> ("live","label", ...)   (labels=True: training/metrics only)
    TextEncoder                        ("task","instruction") -> ("task","text_embedding")
    ReadQueries                        text + ("task","subtask") -> ("uma","read_queries")
    GaussianMemory                     UMA read + write -> ("uma","z_mem"), ("next","memory", ...)
    VisualTokenizer                    obs -> ("policy","z_2d")
    ProprioEncoder                     ("obs","proprio") -> ("policy","z_s")
    Backbone                           [Z_mem; Z_2D; Z_L; Z_S] -> ("policy","context")
    [PointerActionPrior]               context + pointer offsets -> ("policy","action_prior")  (action_prior="pointer")
    DiffusionActionHead                context [+ prior] -> ("policy","action_chunk"), "action"
    CompletionHead                     context [+ pointer offsets, fingers, text, tau] -> ("policy","completion_logit")
    [TargetHead]                       context -> ("policy","target_offset")  (lambda_target > 0: training auxiliary)
    (or [TargetPointer] before the Backbone: object tokens -> ("policy","target_offset"|"z_target"), target_head="pointer")
    MemoryCommit                       keeps the write every k steps and at completion events
    [SubtaskTracker]                   tau += 1 on a predicted completion (subtask_source="predicted")

With ``config.policy.memory = False`` the same modules run but no write lands, so the memory stays
empty and UMA reads only the current frame's tokens (the paper's "w/o memory" row with the same
parameters). ``torchrl.modules.utils.get_primers_from_module(policy)`` gives the env its memory primer.

With ``config.policy.memory_type = "token2d"`` (the paper's 2D vs 3D ablation, a MemoryVLA-style
token bank, ``gm_rl.modules.token_memory``) the memory holds no Gaussians: it stores this frame's 2D
tokens, so the VisualTokenizer comes before it:

    TextEncoder -> ReadQueries -> VisualTokenizer -> TokenMemory -> ProprioEncoder -> Backbone
    -> DiffusionActionHead -> CompletionHead -> MemoryCommit -> [SubtaskTracker]

With the TargetPointer (``target_head="pointer"``, the default) the frame is still perceived as
Gaussians for the pointer's candidates: GaussianEncoder [-> GaussianLabeler] come first and the
TokenMemory also lets the object tokens read the bank (``TokenMemory(objects=True)``), so against
the Gaussian memory only the memory differs. The pointer's cues that read the 3D memory itself
(``pointer_goal_memory``, ``pointer_ghosts``) are refused.

Its env must carry the bank: ``make_env(..., memory=config)`` with the whole ``Config``.
The other ablation switches (``gm_rl.config`` lists them) act inside GaussianMemory.
"""
from __future__ import annotations

import copy

from tensordict.nn import TensorDictSequential

from gm_rl.config import Config, check_variants
from gm_rl.modules.action_head import CompletionHead, DiffusionActionHead
from gm_rl.modules.action_prior import PRIOR, PointerActionPrior, StateActionPrior
from gm_rl.modules.backbone import Backbone, CausalTransformer
from gm_rl.modules.gaussian_encoder import GaussianEncoder
from gm_rl.modules.gaussian_labeler import GaussianLabeler
from gm_rl.modules.gaussian_memory import SUBTASK, GaussianMemory, ReadQueries
from gm_rl.modules.memory_commit import MemoryCommit
from gm_rl.modules.proprio_encoder import ProprioEncoder
from gm_rl.modules.subtask_tracker import SubtaskTracker
from gm_rl.modules.target_head import TargetHead, TargetPointer
from gm_rl.modules.text_encoder import TextEncoder
from gm_rl.modules.token_memory import TokenMemory
from gm_rl.modules.visual_tokenizer import VisualTokenizer

PANDA_PROPRIO_DIM = 25  # qpos 9 + qvel 9 + TCP pose 7


def make_backbone_core(config: Config):
    p, d = config.policy, config.uma.llm_dim
    if p.backbone == "transformer":
        return CausalTransformer(d, p.backbone_layers, p.backbone_heads)
    if p.backbone == "hf":
        from gm_rl.modules.hf_backbone import HFCausalLM, tiny_llama_config

        model = p.backbone_path or tiny_llama_config(hidden_size=d, layers=p.backbone_layers, heads=p.backbone_heads)
        return HFCausalLM(model, d, lora_rank=p.lora_rank)
    raise ValueError(f"PolicyConfig.backbone must be 'transformer' or 'hf', got {p.backbone!r}")


def proprio_dim_of(env) -> int:
    spec = env.observation_spec
    if ("obs", "proprio") not in spec.keys(True, True):
        raise KeyError("make_policy(env=...) needs ('obs','proprio') in the env's observation spec")
    return int(spec["obs", "proprio"].shape[-1])


def make_prior(config: Config, tau) -> PointerActionPrior:
    """The action prior of ``config.policy.prior_context``: on the backbone's context or on the state."""
    p = config.policy
    kwargs = dict(action_dim=p.action_dim, gripper=p.prior_gripper, teacher_offsets=p.prior_teacher_offsets,
                  form=p.prior_form)
    if p.prior_context == "backbone":
        return PointerActionPrior(config.uma.llm_dim, **kwargs)
    if p.prior_context == "state":
        return StateActionPrior(config.uma.llm_dim, config.uma.text_dim, config.memory.time_bands, config.memory.t_max, tau,
                                **kwargs)
    raise ValueError(f"PolicyConfig.prior_context must be 'backbone' or 'state', got {p.prior_context!r}")


def make_policy(config: Config, env=None, *, labels: bool = False, proprio_dim: int | None = None) -> TensorDictSequential:
    """The policy of ``config`` (see the module docstring). ``env``: read proprio width and check the
    memory keys from its specs; ``labels``: insert the ``GaussianLabeler`` (reads ``privileged``)."""
    config = copy.deepcopy(config)
    check_variants(config)
    p, d = config.policy, config.uma.llm_dim
    token2d = p.memory_type == "token2d"
    if env is not None:
        proprio_dim = proprio_dim_of(env)
        key = ("memory", "token") if token2d else ("memory", "mean")
        if config.policy.memory and key not in env.observation_spec.keys(True, True):
            raise KeyError(
                f"the env carries no {key} key (policy.memory_type={p.memory_type!r}): build it with "
                "make_env(..., memory=config), the whole Config"
            )
    if p.subtask_source not in ("predicted", "env"):
        raise ValueError(f"PolicyConfig.subtask_source must be 'predicted' or 'env', got {p.subtask_source!r}")
    tau = SUBTASK if p.subtask_source == "predicted" else ("task", "subtask")
    text, read = TextEncoder(p.text_path), ReadQueries(config, tau)
    visual = VisualTokenizer(d, p.visual, p.visual_hidden, p.visual_grid, p.visual_path)
    if p.target_head not in ("mlp", "pointer"):
        raise ValueError(f"PolicyConfig.target_head must be 'mlp' or 'pointer', got {p.target_head!r}")
    # the pointer chooses among the frame's object tokens (Gaussians of the frozen encoder, whatever the memory)
    pointer = p.lambda_target > 0 and p.target_head == "pointer"

    def perceive():  # (built after the memory: the order its parameters draw from the seed, as ever)
        return [GaussianEncoder(config.encoder, config.memory.feature_dim).freeze()] + ([GaussianLabeler()] if labels else [])

    if token2d:  # the token bank stores this frame's 2D tokens: the tokenizer runs first
        for switch, what in (("pointer_goal_memory", "reads the 3D memory's Gaussians under each token"),
                             ("pointer_ghosts", "points at the 3D memory's ghost bank")):
            if getattr(p, switch):
                raise ValueError(f"PolicyConfig.{switch}=True {what}, which policy.memory_type='token2d' has none of: "
                                 f"set policy.{switch}=False")
        memory = TokenMemory(config, objects=pointer)
        front = (perceive() if pointer else []) + [text, read, visual, memory]
    else:
        memory = GaussianMemory(config, tau)
        front = perceive() + [text, read, memory, visual]
    prior = p.action_prior == "pointer"
    if prior and not pointer:
        raise ValueError("PolicyConfig.action_prior='pointer' builds on the TargetPointer's offsets: it needs "
                         f"target_head='pointer' and lambda_target > 0 (got {p.target_head!r}, {p.lambda_target})")
    if p.pointer_goal_dropout_aux and not p.pointer_goal_label:
        raise ValueError("PolicyConfig.pointer_goal_dropout_aux=True trains the looks-only goal on the goal labels: "
                         "set pointer_goal_label=True too")
    if p.lambda_goal_memory_colour > 0 and not (pointer and p.pointer_goal_memory):
        raise ValueError("PolicyConfig.lambda_goal_memory_colour > 0 trains the colour of the pointer's memory cue: "
                         "set pointer_goal_memory=True (with target_head='pointer')")
    if p.pointer_ghosts and not (pointer and config.memory.ghost_capacity > 0):
        raise ValueError("PolicyConfig.pointer_ghosts=True points at the memory's ghost bank: set memory.ghost_capacity > 0 "
                         f"and target_head='pointer' (got memory.ghost_capacity={config.memory.ghost_capacity}, "
                         f"target_head={p.target_head!r})")
    if p.completion_cues and not pointer:
        raise ValueError("PolicyConfig.completion_cues=True reads the TargetPointer's offsets: it needs target_head='pointer' "
                         f"and lambda_target > 0 (got {p.target_head!r}, {p.lambda_target})")
    modules = front + [
        ProprioEncoder(proprio_dim or PANDA_PROPRIO_DIM, d),
    ] + ([TargetPointer(d, config.uma.text_dim, config.memory.time_bands, config.memory.t_max, tau,
                        relation=p.pointer_relation, goal_looks=p.pointer_goal_looks, hard=p.pointer_hard, hue=p.pointer_hue,
                        goal_token_dropout=p.pointer_goal_token_dropout, goal_colour=p.pointer_goal_colour,
                        goal_dropout_aux=p.pointer_goal_dropout_aux, goal_memory=p.pointer_goal_memory,
                        goal_memory_sharpness=p.pointer_goal_memory_sharpness,
                        goal_memory_colour_label=p.lambda_goal_memory_colour > 0, filter=p.pointer_filter,
                        filter_radius=p.pointer_filter_radius, object_colour=p.pointer_object_colour,
                        ghosts=p.pointer_ghosts)] if pointer else []) + [
        Backbone(d, config.uma.text_dim, make_backbone_core(config), use_memory=True,
                 extra_keys=[("policy", "z_target")] if pointer else []),
    ] + ([make_prior(config, tau)] if prior else []) + [
        DiffusionActionHead(d, p.horizon, p.action_dim, p.head_hidden, p.diffusion_steps, p.inference_steps,
                            p.diffusion_prediction, p.noise_samples, prior_key=PRIOR if prior else None,
                            sample_residual=p.residual),
        CompletionHead(d, p.completion_cues, config.uma.text_dim, config.memory.time_bands, config.memory.t_max, tau),
    ] + ([TargetHead(d)] if p.lambda_target > 0 and not pointer else []) + [
        MemoryCommit(memory.mem_keys, p.write_every, p.completion_source, enabled=p.memory, threshold=p.completion_threshold),
    ] + ([SubtaskTracker(p.completion_threshold, p.completion_confirm)] if p.subtask_source == "predicted" else [])
    policy = TensorDictSequential(*modules)
    policy.config = config
    return policy


def load_policy(checkpoint: str, overrides=()):
    """(policy in eval mode, config, checkpoint state) of a BC checkpoint (sha256 checked): the
    policy is rebuilt from the config stored with it, then ``--set``-style ``overrides``."""
    from gm_rl.checkpoint import load_checkpoint
    from gm_rl.config import apply_overrides, config_from_dict

    state = load_checkpoint(checkpoint)
    cfg = apply_overrides(config_from_dict(state["config"]), list(overrides))
    policy = make_policy(cfg)
    policy.load_state_dict(state["policy"])
    return policy.eval(), cfg, state


def init_from_checkpoint(policy: TensorDictSequential, checkpoint: str) -> list:
    """Load a BC checkpoint's weights into ``policy`` module by module, matched by class in order, so a
    policy with modules the checkpoint predates (e.g. ``PointerActionPrior``) starts from it. The
    checkpoint's own policy is rebuilt from its stored config first (``load_policy``), which makes a
    shape mismatch an error naming the module; weights are copied onto ``policy``'s device. Parameters
    a module has and the checkpoint's lacks (a sub-module added by a config switch, e.g. the pointer's
    ``relation``) keep their initialisation; parameters only the checkpoint has are an error. Returns the
    names of the modules and sub-modules (``TargetPointer.relation``) that kept their initialisation."""
    pool = list(load_policy(checkpoint)[0].module)
    fresh = []
    for module in policy.module:
        match = next((m for m in pool if type(m) is type(module)), None)
        if match is None:
            fresh.append(type(module).__name__)
            continue
        pool.remove(match)
        try:
            missing, unexpected = module.load_state_dict(match.state_dict(), strict=False)
            if unexpected:
                raise RuntimeError(f"parameters this policy lacks: {unexpected}")
        except RuntimeError as err:
            raise ValueError(f"{checkpoint}: its {type(module).__name__} does not fit this policy's: {err}") from err
        fresh += sorted({f"{type(module).__name__}.{key.split('.')[0]}" for key in missing})
    return fresh


def load_parts(policy: TensorDictSequential, checkpoint: str, parts: list) -> list:
    """Copy onto ``policy`` the entries of a BC checkpoint's state whose name contains one of ``parts``
    (e.g. ``["module.3.writer.", "module.3.uma.match"]``: a write stream fitted on its own by
    ``recipes/memory_fit.py``, put into a policy trained apart from it, as the decoupled read/write
    variant allows). Names are the policy's ``state_dict`` keys, so both policies must be built alike;
    a part that matches nothing, or an entry missing from ``policy`` or of another shape, is an error
    naming it. Returns the copied names."""
    theirs = {k: v for k, v in load_policy(checkpoint)[0].state_dict().items() if any(part in k for part in parts)}
    unmatched = [part for part in parts if not any(part in k for k in theirs)]
    if unmatched:
        raise ValueError(f"{checkpoint}: no entry of its policy's state contains {unmatched}")
    mine = policy.state_dict()
    for key, value in theirs.items():
        if key not in mine or mine[key].shape != value.shape:
            got = "missing" if key not in mine else tuple(mine[key].shape)
            raise ValueError(f"{checkpoint}: {key} {tuple(value.shape)} does not fit this policy's ({got})")
    policy.load_state_dict({k: v.to(mine[k].device) for k, v in theirs.items()}, strict=False)
    return sorted(theirs)


def find_module(policy: TensorDictSequential, cls):
    """The first module of type ``cls`` in ``policy``."""
    for module in policy.module:
        if isinstance(module, cls):
            return module
    raise KeyError(f"no {cls.__name__} in the policy")
