"""Pictures people would rather look at than read: view montages of env observations."""
from __future__ import annotations

import os
import tempfile

import numpy as np
import torch


def colorize_depth(depth: torch.Tensor) -> np.ndarray:
    """``depth``: [H, W] metres (0 = no hit) -> [H, W, 3] uint8, near = bright, no hit = black."""
    import matplotlib

    d = depth.detach().cpu().numpy().astype(np.float32)
    hit = d > 0
    out = np.zeros((*d.shape, 3), dtype=np.uint8)
    if hit.any():
        lo, hi = np.percentile(d[hit], [1, 99])
        norm = 1.0 - np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
        out = (matplotlib.colormaps["magma"](norm)[..., :3] * 255).astype(np.uint8)
        out[~hit] = 0
    return out


def colorize_segmentation(seg: torch.Tensor) -> np.ndarray:
    """``seg``: [H, W] int ids (0 = background) -> [H, W, 3] uint8 with a fixed colour per id."""
    s = seg.detach().cpu().numpy().astype(np.int64)
    rng = np.random.default_rng(12345)
    palette = rng.integers(40, 256, size=(max(int(s.max()) + 1, 1) + 1, 3)).astype(np.uint8)
    palette[0] = 0
    return palette[np.clip(s, 0, None)]


def view_montage(td, index=()) -> np.ndarray:
    """Rows rgb / depth / frame-local segmentation, one column per view, of env tensordict ``td``.

    ``td`` holds ``("obs","rgb")`` [..., V, H, W, 3] etc.; ``index`` picks one element of its batch dims.
    Returns [3H, V*W, 3] uint8.
    """
    rgb = td.get(("obs", "rgb"))[index]
    depth = td.get(("obs", "depth"))[index]
    seg = td.get(("obs", "segmentation"))[index]
    rows = [
        np.concatenate([rgb[v].cpu().numpy() for v in range(rgb.shape[0])], axis=1),
        np.concatenate([colorize_depth(depth[v]) for v in range(depth.shape[0])], axis=1),
        np.concatenate([colorize_segmentation(seg[v]) for v in range(seg.shape[0])], axis=1),
    ]
    return np.concatenate(rows, axis=0)


def save_png(image: np.ndarray, path: str) -> str:
    """Write ``image`` [H, W, 3] uint8 to ``path`` atomically (temp file + rename); returns path."""
    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=os.path.dirname(os.path.abspath(path)))
    os.close(fd)
    try:
        Image.fromarray(image).save(tmp, format="PNG")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


# ---------------------------------------------------------------------------- memory behaviour figures
GROUP_COLORS = {"manipulated": "tab:red", "background": "tab:blue", "static_objects": "tab:gray", "robot": "tab:olive"}


def _log10(values: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    return np.log10(np.clip(np.asarray(values, dtype=np.float64), floor, None))


def plot_eta_distribution(groups: dict, path: str, *, title: str = "", note: str = "") -> str:
    """The paper's eta distribution figure: ``groups`` name -> 1-D array of eta values (one per live
    slot and step). Left: histograms on the paper's linear [0, 1] scale; right: violins of log10(eta)
    (readable when eta is tiny). Means, counts and the manipulated / background ratio are printed."""
    import matplotlib.pyplot as plt

    names = [g for g in groups if len(groups[g])]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    bins = np.linspace(0, 1, 41)
    for name in names:
        v = np.asarray(groups[name], dtype=np.float64)
        a.hist(v, bins=bins, density=True, histtype="step", lw=1.8, color=GROUP_COLORS.get(name),
               label=f"{name}: mean {v.mean():.3g} (n={len(v)})")
    a.set_xlabel("eta (linear, paper scale)")
    a.set_ylabel("density")
    a.set_yscale("log")
    a.legend(fontsize=8)
    if names:
        data = [_log10(groups[n]) for n in names]
        parts = b.violinplot(data, showmeans=True, showextrema=True)
        for body, name in zip(parts["bodies"], names):
            body.set_facecolor(GROUP_COLORS.get(name, "tab:purple"))
            body.set_alpha(0.5)
        b.set_xticks(range(1, len(names) + 1), names)
    b.set_ylabel("log10 eta")
    b.axhline(np.log10(0.74), ls=":", color="tab:red", lw=1)
    b.axhline(np.log10(0.06), ls=":", color="tab:blue", lw=1)
    b.text(0.02, 0.02, "dotted: paper's 0.74 (manipulated) and 0.06 (background)", transform=b.transAxes, fontsize=7)
    m = {n: float(np.mean(groups[n])) if len(groups[n]) else float("nan") for n in groups}
    ratio = m.get("manipulated", float("nan")) / m["background"] if m.get("background") else float("nan")
    text = f"mean eta manipulated {m.get('manipulated', float('nan')):.3g}, background {m.get('background', float('nan')):.3g}, ratio {ratio:.3g}"
    fig.suptitle(f"{title}\n{text}" + (f"\n{note}" if note else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_eta_over_time(series: dict, path: str, *, events=(), title: str = "", counts: dict | None = None) -> str:
    """Mean eta per body over one episode: ``series`` name -> [T] (NaN where the memory holds none of
    that body); ``counts`` name -> [T] Gaussians of that body (drawn below); ``events``: steps of
    sub-task completions (grey lines). The eta axis is logarithmic when every value is below 0.05."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2 if counts else 1, 1, figsize=(9, 5.5 if counts else 3.6), sharex=True, squeeze=False)
    a = axes[0, 0]
    finite = np.concatenate([np.asarray(v, dtype=np.float64)[np.isfinite(v)] for v in series.values()] or [np.zeros(0)])
    log = finite.size > 0 and finite.max() < 0.05 and finite.min() > 0
    cmap = plt.get_cmap("tab20")
    colors = {}
    for i, (name, values) in enumerate(series.items()):
        values = np.asarray(values, dtype=np.float64)
        if not np.isfinite(values).any():
            continue
        style = dict(color="k", lw=2.2) if name == "background" else dict(color=cmap(i % 20), lw=1.4)
        line, = a.plot(np.arange(len(values)), values, label=name, **style)
        colors[name] = line.get_color()
    if log:
        a.set_yscale("log")
    a.set_ylabel("mean eta" + (" (log)" if log else ""))
    a.legend(fontsize=7, ncol=3, loc="best")
    for ax in axes[:, 0]:
        for e in events:
            ax.axvline(e, color="gray", lw=0.6, ls="--")
    if counts:
        c = axes[1, 0]
        for name, values in counts.items():
            if name in colors:
                c.plot(np.arange(len(values)), values, color=colors[name], lw=1.2)
        c.set_ylabel("Gaussians in memory")
        c.set_yscale("symlog")
    axes[-1, 0].set_xlabel("step (dashed: sub-task completions)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_memory_size(size, inserted, pruned, path: str, *, capacity: int | None = None, events=(), title: str = "") -> str:
    """Memory size dynamics: live Gaussians per step (top), inserts (green, up) and prunes (red,
    down) per step (bottom); arrays [T]; ``events``: sub-task completion steps; ``capacity``: the cap."""
    import matplotlib.pyplot as plt

    size, inserted, pruned = (np.asarray(x) for x in (size, inserted, pruned))
    steps = np.arange(len(size))
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    a.plot(steps, size, color="k")
    if capacity:
        a.axhline(capacity, ls="--", color="gray", label=f"cap {capacity}")
        a.legend(fontsize=8)
    a.set_ylabel("live Gaussians")
    b.bar(steps, inserted, color="tab:green", label=f"inserted ({int(inserted.sum())})", width=1.0)
    b.bar(steps, -pruned, color="tab:red", label=f"pruned ({int(pruned.sum())})", width=1.0)
    for e in events:
        for ax in (a, b):
            ax.axvline(e, color="gray", lw=0.6, ls="--")
    b.set_ylabel("per step")
    b.set_xlabel("step (dashed: sub-task completions)")
    b.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_body_trace(series: dict, path: str, *, occluded=None, token_names: dict | None = None, events=(), title: str = "") -> str:
    """One body's memory Gaussians through an episode (``gm_rl.memory_analysis.body_slot_trace``
    stacked over steps: dict of arrays [T]): how many the memory holds, inserts, prunes and evicts;
    their centroid's distance to the body and to the TCP; their mean eta, evidence and existence; and
    the body of the observation token that carries most of their matched mass (``token_names``:
    label -> name). ``occluded`` [T] bool: steps no camera sees the body (shaded)."""
    import matplotlib.pyplot as plt

    s = {k: np.asarray(v, dtype=float) for k, v in series.items()}
    steps = np.arange(len(s["held"]))
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    a, b, c, d = axes
    a.plot(steps, s["held"], color="k", label="held")
    a.bar(steps, s["inserted"], color="tab:green", width=1.0, label=f"inserted ({int(s['inserted'].sum())})")
    a.bar(steps, -s["lost_pruned"], color="tab:red", width=1.0, label=f"pruned ({int(s['lost_pruned'].sum())})")
    a.bar(steps, -s["lost_evicted"], bottom=-s["lost_pruned"], color="tab:purple", width=1.0,
          label=f"evicted ({int(s['lost_evicted'].sum())})")
    a.set_ylabel("Gaussians")
    b.plot(steps, s["to_body_cm"], color="tab:blue", label="centroid to body")
    b.plot(steps, s["to_tcp_cm"], color="tab:orange", label="centroid to TCP")
    b.set_ylabel("cm")
    for key, colour in (("eta", "tab:red"), ("evidence", "tab:green"), ("existence", "k")):
        c.plot(steps, s[key], color=colour, label=key)
    c.set_yscale("log")
    c.set_ylabel("mean over its slots")
    names = token_names or {}
    top = s["top_token_body"]
    labels = sorted(set(int(x) for x in top if x > -2))
    ypos = {v: i for i, v in enumerate(labels)}
    d.scatter(steps[top > -2], [ypos[int(x)] for x in top[top > -2]], c=s["top_token_share"][top > -2], cmap="viridis",
              vmin=0, vmax=1, s=12)
    d.set_yticks(range(len(labels)), [names.get(v, str(v)) for v in labels], fontsize=7)
    d.set_ylabel("top matched token")
    d.set_xlabel("step (shaded: no camera sees the body; dashed: sub-task completions; colour: its share of the mass)")
    for ax in axes:
        if occluded is not None:
            occ = np.asarray(occluded, dtype=bool)
            for t in steps[occ]:
                ax.axvspan(t - 0.5, t + 0.5, color="0.9", lw=0, zorder=0)
        for e in events:
            ax.axvline(e, color="gray", lw=0.6, ls="--")
        if ax is not d:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_image_grid(rows: list, path: str, *, row_labels=(), col_labels=(), title: str = "", scale: float = 1.6) -> str:
    """A grid of images: ``rows`` list of lists of [H, W, 3] uint8 or float [0, 1] images, with row
    and column labels (e.g. rgb / memory render / eta heatmap rows, one column per time)."""
    import matplotlib.pyplot as plt

    nr, nc = len(rows), max(len(r) for r in rows)
    fig, axes = plt.subplots(nr, nc, figsize=(scale * nc + 1.2, scale * nr + 0.6), squeeze=False)
    for i, row in enumerate(rows):
        for j in range(nc):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j < len(row):
                ax.imshow(row[j])
            else:
                ax.axis("off")
            if i == 0 and j < len(col_labels):
                ax.set_title(col_labels[j], fontsize=8)
            if j == 0 and i < len(row_labels):
                ax.set_ylabel(row_labels[i], fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def label_colors(body, num_bodies: int):
    """Colours [N, 3] (torch float) of each Gaussian's ground-truth body: robot grey, background
    beige, body k the k-th tab20 colour."""
    import matplotlib
    import torch

    cmap = matplotlib.colormaps["tab20"]
    table = torch.tensor([cmap(i % 20)[:3] for i in range(max(num_bodies, 1))], dtype=torch.float32)
    b = body.long()
    out = table[(b - 1).clamp(0, max(num_bodies - 1, 0))]
    out = torch.where((b == 0).unsqueeze(-1), torch.tensor([0.85, 0.8, 0.65]), out)
    return torch.where((b < 0).unsqueeze(-1), torch.tensor([0.45, 0.45, 0.45]), out)


def memory_render_rows(frames: dict, eta, times, *, scale: int = 2, num_bodies: int, min_opacity: float = 0.6):
    """The rows of the paper's qualitative memory figure at steps ``times`` of one episode.

    frames: dict of [T, ...] tensors: the memory read at each step (``mean``, ``log_scale``, ``quat``,
    ``opacity``, ``color``, ``valid``, ``body`` labels) and the first view's ``rgb`` [T,H,W,3],
    ``intrinsics`` [T,3,3], ``cam2world`` [T,4,4]; eta [T, N]. Returns (rows, (lo, hi)): rows rgb,
    memory colour render, eta heatmap on the paper's linear scale, eta heatmap of log10(eta) over
    [lo, hi] (the episode's 1st-99th percentiles), ground-truth body; renders at ``scale`` x the
    image size. The heatmap and label rows draw every Gaussian with opacity at least
    ``min_opacity`` so that colour, not the (learned, often low) opacity, is what one sees.
    """
    import torch
    from tensordict import TensorDict

    from gm_rl.render import render_memory

    live = eta[frames["valid"].bool()]
    live = live[live > 0]
    if live.numel():
        lo, hi = (float(torch.log10(torch.quantile(live.double(), q))) for q in (0.01, 0.99))
    else:
        lo, hi = -6.0, 0.0
    hi = hi if hi > lo else lo + 1.0
    rows = [[], [], [], [], []]
    for t in times:
        mem = TensorDict({k: frames[k][t] for k in ("mean", "log_scale", "quat", "opacity", "color", "valid")}, batch_size=[])
        solid = mem.clone()
        solid.set("opacity", mem.get("opacity").clamp(min=min_opacity))
        k = frames["intrinsics"][t].clone().float()
        k[:2] *= scale
        c2w = frames["cam2world"][t].float()
        h, w = (int(x) * scale for x in frames["rgb"].shape[1:3])
        rgb = frames["rgb"][t].numpy()
        rows[0].append(np.repeat(np.repeat(rgb, scale, 0), scale, 1))
        rows[1].append(render_memory(mem, k, c2w, h, w).numpy())
        rows[2].append(render_memory(solid, k, c2w, h, w, eta=eta[t]).numpy())
        scaled = ((torch.log10(eta[t].clamp(min=1e-12)) - lo) / (hi - lo)).clamp(0, 1)
        rows[3].append(render_memory(solid, k, c2w, h, w, eta=scaled).numpy())
        solid.set("color", label_colors(frames["body"][t], num_bodies))
        rows[4].append(render_memory(solid, k, c2w, h, w).numpy())
    return rows, (lo, hi)


def _render_times(length: int, events, n: int) -> list:
    """``n`` steps of an episode: the first, the last and the sub-task completions, then evenly spaced."""
    picks = {0, length - 1, *[int(e) for e in events if 0 <= e < length]}
    grid = [round(i * (length - 1) / max(n - 1, 1)) for i in range(n)]
    for t in grid:
        if len(picks) >= n:
            break
        picks.add(int(t))
    return sorted(picks)[:n]


def behaviour_figures(episodes: list, body_names, *, out: str, prefix: str, title: str, capacity: int | None = None,
                      show: int = 0, render_times: int = 6, scale: int = 2, note: str = "") -> dict:
    """The four memory-behaviour figures of ``recipes/memory_behaviour.py`` from episode records
    (``gm_rl.memory_analysis.replay_episode`` / ``EpisodeRecorder`` dicts): (a) eta distribution of
    manipulated vs background Gaussians over all episodes, (b) mean eta per body over episode
    ``show``, (c) its memory size with inserts and prunes, (d) its memory renders with the eta
    heatmap (when the episode kept ``frames``). Returns dict(paths, render_steps, render_log_range)."""
    from gm_rl import memory_analysis as ma

    os.makedirs(out, exist_ok=True)
    paths = {}

    def path(suffix):
        paths[suffix] = os.path.join(out, f"{prefix}_{suffix}.png")
        return paths[suffix]

    groups = ma.episode_eta_groups(episodes)
    plot_eta_distribution({g: v.numpy() for g, v in groups.items()}, path("eta_distribution"),
                          title=f"eta of live memory Gaussians, {title}", note=note or "every live slot at every step")
    show = min(show, len(episodes) - 1)
    ep = episodes[show]
    events = ep["subtask_done"].nonzero().flatten().tolist()
    mean, count = ma.per_object_eta(ep["eta"], ep["body"].long(), ep["valid"], len(body_names))
    cols = ma.per_object_columns(body_names)
    series = {c: mean[:, i].numpy() for i, c in enumerate(cols) if count[:, i].any()}
    counts = {c: count[:, i].numpy() for i, c in enumerate(cols) if count[:, i].any()}
    plot_eta_over_time(series, path("eta_over_time"), events=events, counts=counts,
                       title=f"mean eta per body, episode {show} ({ep['eta'].shape[0]} steps), {title}")
    plot_memory_size(ep["size"].numpy(), ep["inserted"].numpy(), ep["pruned"].numpy(), path("memory_size"),
                     capacity=capacity, events=events, title=f"memory size, episode {show}, {title}")
    result = dict(paths=paths, render_steps=None, render_log_range=None)
    if "frames" in ep:
        times = _render_times(ep["eta"].shape[0], events, render_times)
        rows, (lo, hi) = memory_render_rows(ep["frames"], ep["eta"], times, scale=scale, num_bodies=len(body_names))
        plot_image_grid(
            rows, path("renders"), col_labels=[f"step {t}" for t in times],
            row_labels=["rgb (front)", "memory render", "eta heatmap\n(linear 0..1)",
                        f"eta heatmap\n(log, 1e{lo:.1f}..1e{hi:.1f})", "ground-truth body"],
            title=f"memory of episode {show} from the front camera (blue = preserve, red = update), {title}")
        result.update(render_steps=times, render_log_range=[lo, hi])
    return result


def success_by_horizon_styles(rows: list, labels: dict | None = None) -> dict:
    """Each variant's line in ``plot_success_by_horizon``: ``{variant: (colour, legend text)}``, the
    same on every panel (a task's rows may list the variants in another order, or lack some). The
    legend gives the variant's seeds: "(2 seeds)", or "(1-2 seeds)" where tasks differ."""
    out = {}
    for i, variant in enumerate(dict.fromkeys(r["variant"] for r in rows)):
        seeds = sorted({int(r.get("seeds", 1)) for r in rows if r["variant"] == variant})
        count = str(seeds[0]) if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]}"
        name = (labels or {}).get(variant, variant)
        out[variant] = (f"C{i % 10}", f"{name} ({count} seed{'s' * (seeds[-1] > 1)})")
    return out


def plot_success_by_horizon(rows: list, path: str, *, labels: dict | None = None, title: str = "") -> str:
    """Success rate against the number of sub-tasks: one panel per task, one line per variant.

    ``rows``: ``gm_rl.ablation.summarise`` rows (variant, task, horizon, mean 0..1, episodes,
    successes; pooled over seeds); ``labels``: variant -> legend text (default: the name). Bars are
    the 95% Wilson interval of the pooled episodes, so a single seed still shows how far 50
    episodes can be trusted. A variant keeps its colour on every panel and has one legend entry
    (``success_by_horizon_styles``). Returns ``path``."""
    import matplotlib.pyplot as plt

    from gm_rl.ablation import wilson_interval

    if not rows:
        raise ValueError("plot_success_by_horizon: no rows (expected gm_rl.ablation.summarise rows)")
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    styles = success_by_horizon_styles(rows, labels)
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks) + 0.8, 3.6), squeeze=False, sharey=True)
    handles = {}
    for ax, task in zip(axes[0], tasks):
        for i, (variant, (colour, label)) in enumerate(styles.items()):
            rs = sorted((r for r in rows if r["task"] == task and r["variant"] == variant), key=lambda r: r["horizon"])
            if not rs:
                continue
            ks = np.array([int(r["horizon"]) for r in rs])
            mean = np.array([100 * r["mean"] for r in rs])
            lo, hi = np.array([[100 * b for b in wilson_interval(int(r["successes"]), int(r["episodes"]))]
                               for r in rs]).T
            handles[variant] = ax.errorbar(ks + 0.04 * (i - 1), mean, yerr=[mean - lo, hi - mean], marker="o",
                                           capsize=3, color=colour, label=label)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("sub-tasks per episode")
        ax.set_xticks(sorted({int(r["horizon"]) for r in rows if r["task"] == task}))
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success (%), bars: 95% Wilson interval")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.legend([handles[v] for v in styles], [label for _, label in styles.values()], fontsize=7, loc="upper center",
               bbox_to_anchor=(0.5, 0.0), ncol=2, frameon=False)
    fig.savefig(path, dpi=110, bbox_inches="tight")  # (the legend sits under the panels, clear of the lines)
    plt.close(fig)
    return path

