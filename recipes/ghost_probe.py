"""Where was the cube? Whether `GM-PutBack-v1`'s put-back goal can be read off what the memory
removed, before any policy is trained for it.

    bash scripts/gm python recipes/ghost_probe.py data/demos/GM-PutBack-v1_three_view_64_k3-4 \
        --set memory.write_rule=geometric --set memory.capacity=4096 --out docs/

A put-back's goal is the cube's original place, and nothing in the scene marks it: the memory's
geometric write (``memory.write_rule=geometric``) fades the cube's first copy once the cameras see
the table through it. This replays recorded expert demonstrations through a memory write stream
(``gm_rl.memory_analysis.MemoryStream``: frozen encoder, teacher-forced sub-tasks and events; the
bc_curriculum config with ``--set`` overrides, untrained weights unless ``--checkpoint``, as
``recipes/memory_cue_probe.py``; nothing is trained, no action taken) and keeps every Gaussian a write removes
(``ops.retired_slots``): its *ghost*. At the first step of each put-back it asks where the ghosts
put the cube, by two rules:

- **label** (privileged, an upper bound): the ghosts of the cube's own body;
- **colour** (what a policy could do): the ghosts whose hue is nearest the named colour's among
  the palette (``hue_features``, shading-invariant) and that no live memory Gaussian of that hue
  lies within ``--clear-radius`` of: places the colour has vanished from. (Without that test the
  cube's marker, whose Gaussians the write also retires now and then while it stays where it is,
  pulls the centroid 10 cm off.)

- **bank** (with ``--set memory.ghost_capacity=G``): the memory's own ghost bank
  (``gm_rl.memory.ghosts``), G entries of one retired object each, as a policy reads it: the
  earliest-created entry of the named hue that has vanished (``vanished_ghosts``).

The first two rules take their ghosts of the earliest insertion step (the cube as first seen) and compares
their median with the cube's original centre (``("privileged","goal_pos")``). The task counts a
put-back within 2.5 cm (3D); the ghosts lie on the cube's visible surface, so their median sits
about a half-size above its centre, and the xy error is reported too.

Writes ``<out>/ghost_probe_<env>.md`` and ``.json`` (one row per put-back).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import memory_quality  # noqa: E402  (the variant configs and weights, shared with this probe)

TOLERANCE_CM = 2.5  # GM-PutBack-v1's goal_thresh
RULES = ("label", "colour", "bank")  # "bank" only with memory.ghost_capacity > 0


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("demo_dir", help="a GM-PutBack-v1 DemoDataset root")
    p.add_argument("--episodes", type=int, default=0, help="the first N episodes (0: all)")
    p.add_argument("--checkpoint", default=None, help="weights and base config of the write stream")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--clear-radius", type=float, default=0.03, help="metres: a ghost this close to a live Gaussian "
                   "of its hue does not count for the colour rule")
    p.add_argument("--seed", type=int, default=0, help="the encoder's pixel-sampling seed")
    p.add_argument("--out", default="docs")
    return p.parse_args(argv)


def palette_hue_class(colour: torch.Tensor, palette: torch.Tensor, min_chroma: float = 0.1) -> torch.Tensor:
    """Nearest palette entry by hue: colour [..., 3] rgb, palette [P, 3] rgb -> long [...] (-1 where
    the colour is too grey for a hue: chroma < ``min_chroma``)."""
    from gm_rl.modules.target_head import hue_features

    h, hp = hue_features(colour), hue_features(palette)
    angle = torch.atan2(h[..., 1], h[..., 0]).unsqueeze(-1)
    angle_p = torch.atan2(hp[:, 1], hp[:, 0])
    gap = torch.remainder(angle - angle_p + torch.pi, 2 * torch.pi) - torch.pi
    cls = gap.abs().argmin(-1)
    return torch.where(h[..., 2] >= min_chroma, cls, torch.full_like(cls, -1))


def earliest_centre(mean: torch.Tensor, t_created: torch.Tensor, select: torch.Tensor):
    """Coordinate-wise median [3] of the selected Gaussians of the earliest insertion step, and how
    many there are: mean [G, 3], t_created [G], select bool [G] -> (centre [3] or None, count). The
    median, as one stray Gaussian (a marker's edge) moved a mean of ten by 2 cm."""
    if not bool(select.any()):
        return None, 0
    first = t_created[select].min()
    use = select & (t_created == first)
    return mean[use].median(0).values, int(use.sum())


def vanished(ghost_mean: torch.Tensor, live_mean: torch.Tensor, radius: float) -> torch.Tensor:
    """bool [G]: ghosts [G, 3] with no live Gaussian [L, 3] within ``radius`` metres."""
    if live_mean.shape[0] == 0:
        return torch.ones(ghost_mean.shape[0], dtype=torch.bool)
    return torch.cdist(ghost_mean, live_mean).min(-1).values > radius


def bank_centre(memory, palette: torch.Tensor, colour: int, clear_radius: float = 0.03):
    """The memory's own ghost bank (``MemoryConfig.ghost_capacity``, ``gm_rl.memory.ghosts``): the mean
    of the earliest-created entry of palette hue ``colour`` that has vanished (no live Gaussian of its
    rgb within ``clear_radius``), and its Gaussian count; (None, 0) when there is none. memory: [] with
    a ghost bank of G entries."""
    from gm_rl.memory.ghosts import vanished_ghosts

    bank = memory.get("ghost")
    select = vanished_ghosts(memory.unsqueeze(0), clear_radius)[0] & (palette_hue_class(bank.get("color"), palette) == colour)
    if not bool(select.any()):
        return None, 0
    first = torch.where(select, bank.get("t_created"), torch.iinfo(torch.int64).max).argmin()
    return bank.get("mean")[first], int(bank.get("count")[first])


def replay_ghosts(stream, episode, at: set):
    """Replay ``episode`` [T] through ``stream`` from an empty memory, keeping every retired
    Gaussian, up to the last step in ``at``. Yields (t, ghosts, memory) at each step t in ``at``:
    ghosts a dict of mean [G,3], color [G,3], t_created [G], body [G] of everything retired before
    step t's write, memory [] the one read."""
    from gm_rl.memory.ops import retired_slots

    memory = stream.empty(1)
    keys = dict(mean="mean", color="color", t_created="t_created", body=("label", "body_id"))
    kept = {k: [memory.get(src)[0][:0]] for k, src in keys.items()}  # empty, of the right shapes and dtypes
    for t in range(min(episode.shape[0], max(at, default=-1) + 1)):
        if t in at:  # stacked only where asked: the lists grow every step
            yield t, {k: torch.cat(v) for k, v in kept.items()}, memory[0]
        _, committed = stream.step(episode[t:t + 1], memory, t)
        gone = retired_slots(memory, committed)[0]
        for key, src in keys.items():
            kept[key].append(memory.get(src)[0][gone].clone())
        memory = committed


def put_back_rows(stream, episode, palette: torch.Tensor, episode_index: int, clear_radius: float = 0.03) -> list:
    """One row per put-back sub-task of ``episode``: the ghosts' errors at its first step."""
    kind = episode.get(("privileged", "subtask_kind")).reshape(-1)
    subtask = episode.get(("task", "subtask")).reshape(-1)
    starts = {t for t in range(len(kind)) if kind[t] == 2 and (t == 0 or subtask[t] != subtask[t - 1])}
    rows = []
    for t, ghosts, memory in replay_ghosts(stream, episode, starts):
        goal = episode.get(("privileged", "goal_pos"))[t].float()
        colour = int(episode.get(("privileged", "target_color"))[t].reshape(-1)[0])
        pose = episode.get(("privileged", "object_pose"))[t].float()
        body = int((pose[:, :3] - episode.get(("privileged", "target_pose"))[t, :3]).norm(dim=-1).argmin()) + 1
        row = dict(episode=episode_index, step=t, subtask=int(subtask[t]), colour=colour, ghosts=int(ghosts["mean"].shape[0]))
        live = memory.get("mean")[memory.get("valid") & (palette_hue_class(memory.get("color"), palette) == colour)]
        hue = palette_hue_class(ghosts["color"], palette) == colour
        rules = dict(label=ghosts["body"] == body, colour=hue & vanished(ghosts["mean"], live, clear_radius))
        centres = {rule: earliest_centre(ghosts["mean"], ghosts["t_created"], select) for rule, select in rules.items()}
        if ("ghost", "valid") in memory.keys(True):
            centres["bank"] = bank_centre(memory, palette, colour, clear_radius)
        for rule, (centre, n) in centres.items():
            row[f"{rule}_n"] = n
            row[f"{rule}_cm"] = None if centre is None else float((centre - goal).norm() * 100)
            row[f"{rule}_xy_cm"] = None if centre is None else float((centre - goal)[:2].norm() * 100)
        rows.append(row)
    return rows


def summary(rows: list, rule: str) -> dict:
    found = [r for r in rows if r[f"{rule}_cm"] is not None]
    within = [r for r in found if r[f"{rule}_cm"] <= TOLERANCE_CM]
    within_xy = [r for r in found if r[f"{rule}_xy_cm"] <= TOLERANCE_CM]
    mean = lambda k: sum(r[k] for r in found) / len(found) if found else float("nan")  # noqa: E731
    return dict(put_backs=len(rows), found=len(found), within=len(within), within_xy=len(within_xy),
                mean_cm=mean(f"{rule}_cm"), mean_xy_cm=mean(f"{rule}_xy_cm"))


def main(argv=None):
    args = parse_args(argv)
    from tqdm import tqdm

    from gm_rl import memory_analysis as ma
    from gm_rl.checkpoint import load_checkpoint
    from gm_rl.data import DemoDataset
    from gm_rl.envs.tasks.put_back import PALETTE
    from gm_rl.policy import make_policy

    dataset = DemoDataset(args.demo_dir)
    env_id = dataset.info.get("config", {}).get("env_id") or dataset.metas[0]["env_id"]
    if env_id != "GM-PutBack-v1":
        raise ValueError(f"demo_dir {args.demo_dir} must hold GM-PutBack-v1 demonstrations (its put-backs), got {env_id}")
    state = load_checkpoint(args.checkpoint) if args.checkpoint else None
    cfg, _ = memory_quality.variant_config(memory_quality._bc_recipe(), [a for o in args.overrides for a in ("--set", o)], state)
    if not cfg.memory.label:
        raise ValueError("ghost_probe's label rule reads the memory's ground-truth labels: it needs memory.label=True")
    if cfg.memory.write_rule != "geometric":
        print(f"note: memory.write_rule={cfg.memory.write_rule}: the ghosts are what that rule prunes")
    torch.manual_seed(args.seed)
    policy = make_policy(cfg)
    if state is not None:
        ma.load_policy_weights(policy, state["policy"])
    stream = ma.MemoryStream(policy.eval(), seed=args.seed)
    palette = torch.tensor([rgba[:3] for _, rgba in PALETTE])
    indices = list(range(len(dataset)))[: args.episodes or None]
    rows = []
    for i in tqdm(indices, desc="replaying"):
        rows += put_back_rows(stream, dataset.episode(i), palette, i, args.clear_radius)
    result = dict(checkpoint=args.checkpoint, demo_dir=args.demo_dir, overrides=args.overrides, rows=rows,
                  summary={rule: summary(rows, rule) for rule in RULES if rows and f"{rule}_cm" in rows[0]})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"ghost_probe_{env_id}.json").write_text(json.dumps(result, indent=1))
    lines = [f"# Ghost probe on `{env_id}`", "", f"{len(rows)} put-backs of {len(indices)} expert demonstrations "
             f"(`{args.demo_dir}`), memory write rule `{cfg.memory.write_rule}`, "
             f"weights {'of `' + args.checkpoint + '`' if args.checkpoint else 'untrained'}.", "",
             f"| rule | put-backs | with ghosts | within {TOLERANCE_CM} cm | within {TOLERANCE_CM} cm in xy | mean cm | mean xy cm |",
             "|---|---|---|---|---|---|---|"]
    for rule, s in result["summary"].items():
        lines.append(f"| {rule} | {s['put_backs']} | {s['found']} | {s['within']} | {s['within_xy']} "
                     f"| {s['mean_cm']:.1f} | {s['mean_xy_cm']:.1f} |")
    command = " ".join(sys.argv[1:] if argv is None else argv)
    lines += ["", f"Command: `bash scripts/gm python recipes/ghost_probe.py {command}`", ""]
    (out / f"ghost_probe_{env_id}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return result


if __name__ == "__main__":
    main()
