"""``DiffusionActionHead`` and ``CompletionHead``: what the backbone's context turns into.

Diffusion head (paper: "decoded by a diffusion-based action head into a_t = [dp, dr, g]"; the design
follows Diffusion Policy / CogACT): a denoising MLP f(x_k, k, context) over an action chunk of H
steps that predicts the clean chunk (``prediction="sample"``, the default: for 7-d actions it fits
several times faster than noise prediction in our tests) or the noise (``"epsilon"``), trained with DDPM (``diffusers.DDPMScheduler``, 100 steps, squaredcos schedule) and
sampled with DDIM (``diffusers.DDIMScheduler``, 10 steps). Actions are in ``pd_ee_delta_pose`` units
([-1, 1]), so samples are clipped to that box.

Keys: reads ``("policy","context")`` [B,d] (and, with ``prior_key``, a prior action [B,A]: it then
denoises the residual chunk and adds the prior back); ``DiffusionActionHead`` writes ``("policy","action_chunk")``
[B,H,A] and ``action`` [B,A] (the chunk's first step: receding-horizon control); ``CompletionHead``
writes ``("policy","completion_logit")`` [B,1] (sub-task completion, trained with BCE).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from gm_rl.encodings import pe_time
from gm_rl.losses import weighted_mean
from gm_rl.modules.target_head import _zero_mlp, fourier


def timestep_embedding(k: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps k [B] -> [B, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=k.device) / half)
    angles = k.float().unsqueeze(-1) * freqs
    return torch.cat([angles.sin(), angles.cos()], -1)


class DenoiseNet(nn.Module):
    """f(x_k [B,H*A], k [B], context [B,d]) -> [B,H*A]: residual MLP conditioned by concatenation."""

    def __init__(self, flat_dim: int, context_dim: int, hidden: int, blocks: int = 3, time_dim: int = 32):
        super().__init__()
        self.time_dim = time_dim
        self.inp = nn.Linear(flat_dim + context_dim + time_dim, hidden)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.Mish(), nn.Linear(hidden, hidden))
            for _ in range(blocks)
        )
        self.out = nn.Linear(hidden, flat_dim)

    def forward(self, x, k, context):
        h = self.inp(torch.cat([x, context, timestep_embedding(k, self.time_dim)], -1))
        for block in self.blocks:
            h = h + block(h)
        return self.out(h)


class DiffusionActionHead(TensorDictModuleBase):
    out_keys = [("policy", "action_chunk"), "action"]

    def __init__(self, dim: int, horizon: int, action_dim: int = 7, hidden: int = 256,
                 train_steps: int = 100, inference_steps: int = 10, prediction: str = "sample", noise_samples: int = 1,
                 prior_key=None, sample_residual: bool = True):
        super().__init__()
        # prior_key (e.g. ("policy","action_prior") [B,A]): the head denoises the residual chunk
        # a_{t:t+H} - prior, which spans [-2, 2] (gm_rl.modules.action_prior)
        self.prior_key, self.sample_residual = prior_key, sample_residual  # False: act with the prior alone
        self.in_keys = [("policy", "context")] + ([prior_key] if prior_key is not None else [])
        from diffusers import DDIMScheduler, DDPMScheduler

        if prediction not in ("sample", "epsilon"):
            raise ValueError(f"PolicyConfig.diffusion_prediction must be 'sample' or 'epsilon', got {prediction!r}")
        self.horizon, self.action_dim, self.prediction = horizon, action_dim, prediction
        self.noise_samples = noise_samples
        self.net = DenoiseNet(horizon * action_dim, dim, hidden)
        kwargs = dict(num_train_timesteps=train_steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                      clip_sample_range=1.0 if prior_key is None else 2.0, prediction_type=prediction)
        self.train_scheduler = DDPMScheduler(**kwargs)
        self.sample_scheduler = DDIMScheduler(**kwargs)
        self.sample_scheduler.set_timesteps(inference_steps)
        self.generator = None  # a torch.Generator makes sampling reproducible

    def loss(self, context: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, *,
             noise: torch.Tensor | None = None, k: torch.Tensor | None = None, parts: bool = False,
             prior: torch.Tensor | None = None):
        """DDPM loss (on the clean chunk or the noise, ``prediction``). context [B,d]; target chunk [B,H,A]
        in [-1,1]; mask [B,H] (False: padding); prior [B,A] (with ``prior_key``: the loss is on the
        residual target - prior, the prior detached: it has its own loss). ``noise`` [B,n,H*A] and diffusion steps ``k`` [B,n] (n =
        ``noise_samples``) may be given (``draw_noise``) so the loss of a sample does not depend on
        which batch or rank it is in; drawn here otherwise. ``parts``: (numerator, denominator)."""
        b, n = context.shape[0], self.noise_samples
        if prior is not None:
            target = target - prior.detach().unsqueeze(1)
        if noise is None:
            noise, k = self.draw_noise(b)
        if n > 1:  # several noise draws per context: a cheap, lower-variance gradient
            context, target = context.repeat(n, 1), target.repeat(n, 1, 1)
            mask = None if mask is None else mask.repeat(n, 1)
        # [B, n, ...] -> [n*B, ...], the order of repeat(): row j*B + i is draw j of sample i
        noise = noise.transpose(0, 1).reshape(n * b, -1).to(context.device)
        k = k.transpose(0, 1).reshape(n * b).to(context.device)
        x0 = target.reshape(n * b, -1)
        noisy = self.train_scheduler.add_noise(x0, noise, k)
        goal = x0 if self.prediction == "sample" else noise
        err = (self.net(noisy, k, context) - goal).pow(2).reshape(n * b, self.horizon, self.action_dim).mean(-1)
        return weighted_mean(err, torch.ones_like(err) if mask is None else mask, parts)

    def draw_noise(self, *batch_shape: int, generator: torch.Generator | None = None):
        """Training noise [*batch_shape, n, H*A] and diffusion steps [*batch_shape, n] from ``generator``."""
        n, flat = self.noise_samples, self.horizon * self.action_dim
        noise = torch.randn(*batch_shape, n, flat, generator=generator)
        k = torch.randint(0, self.train_scheduler.config.num_train_timesteps, (*batch_shape, n), generator=generator)
        return noise, k

    @torch.no_grad()
    def sample(self, context: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """DDIM sampling: context [B,d] (and prior [B,A]) -> action chunk [B,H,A] in [-1,1]."""
        b = context.shape[0]
        if prior is not None and not self.sample_residual:
            return prior.unsqueeze(1).expand(b, self.horizon, self.action_dim).clamp(-1.0, 1.0)
        x = torch.randn(b, self.horizon * self.action_dim, generator=self.generator, device=context.device)
        for k in self.sample_scheduler.timesteps:
            out = self.net(x, k.expand(b).to(context.device), context)
            x = self.sample_scheduler.step(out, k, x).prev_sample
        x = x.reshape(b, self.horizon, self.action_dim)
        if prior is not None:
            x = x + prior.unsqueeze(1)
        return x.clamp(-1.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        prior = tensordict.get(self.prior_key) if self.prior_key is not None else None
        chunk = self.sample(tensordict.get(("policy", "context")), prior)
        tensordict.set(("policy", "action_chunk"), chunk)
        tensordict.set("action", chunk[:, 0])
        return tensordict


class CompletionHead(TensorDictModuleBase):
    """Sub-task completion from the backbone's context: ``("policy","context")`` [B,d] ->
    ``("policy","completion_logit")`` [B,1].

    ``cues=True`` (``PolicyConfig.completion_cues``, beyond the paper) adds a zero-initialised MLP over
    the direct cues of a finished sub-task to the logit: the pointer's offsets (object - TCP, goal -
    TCP; detached, so L_complete does not move the pointer) as Fourier features, the finger joints, the
    instruction and tau. It then also reads ``("policy","target_offset")`` [B,6] (0.1 m units),
    ``("obs","proprio")`` [B,P] (finger joints at ``[..., 7:9]``), ``("task","text_embedding")``
    [B,D_text] and tau [B,1]. Why: with the context alone the head learned to fire late, then fired
    during pick_place with put_in_bin's cube still in its bin (session 13: tau ahead of the env at
    the end in 43 of 44 episodes at 3 sub-tasks); "the named object is at its goal and released" is a
    function of exactly these inputs. Zero-initialised, a checkpoint without them starts unchanged.
    """

    in_keys = [("policy", "context")]
    out_keys = [("policy", "completion_logit")]

    def __init__(self, dim: int, cues: bool = False, text_dim: int = 0, time_bands: int = 0, t_max: int = 1,
                 subtask_key=("policy", "subtask")):
        super().__init__()
        if cues and (text_dim <= 0 or time_bands <= 0):
            raise ValueError(f"CompletionHead(cues=True) needs text_dim and time_bands > 0, got {text_dim}, {time_bands}")
        self.net = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 1))
        self.cues = _zero_mlp(6 * 9 + 2 + text_dim + 2 * time_bands, 1, hidden=dim) if cues else None
        if cues:
            self.in_keys = self.in_keys + [("policy", "target_offset"), ("obs", "proprio"), ("task", "text_embedding"),
                                           subtask_key]
        self.subtask_key, self.time_bands, self.t_max = subtask_key, time_bands, t_max

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        context = tensordict.get(("policy", "context"))
        logit = self.net(context)
        if self.cues is not None:
            offset = tensordict.get(("policy", "target_offset"), None)
            if offset is None:
                raise KeyError("CompletionHead(cues=True) reads ('policy','target_offset') [B,6]: it needs the "
                               "TargetPointer before it (PolicyConfig.target_head='pointer')")
            fingers = tensordict.get(("obs", "proprio"))[..., 7:9].to(context.dtype) * 20  # metres -> ~[0, 1]
            text = tensordict.get(("task", "text_embedding")).to(context.dtype)
            tau = tensordict.get(self.subtask_key).reshape(-1)
            time = pe_time(tau, 2 * self.time_bands, self.t_max).to(context.dtype)
            logit = logit + self.cues(torch.cat([fourier(offset.detach()), fingers, text, time], -1))
        tensordict.set(("policy", "completion_logit"), logit)
        return tensordict

    @staticmethod
    def loss(logit: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, pos_weight: float = 10.0,
             parts: bool = False):
        """BCE of logits [B,1] against completion events [B,1]; events are rare, so positives weigh more."""
        w = torch.as_tensor(pos_weight, device=logit.device)
        err = F.binary_cross_entropy_with_logits(logit, target.float(), pos_weight=w, reduction="none").squeeze(-1)
        return weighted_mean(err, torch.ones_like(err) if mask is None else mask, parts)
