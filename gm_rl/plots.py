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
