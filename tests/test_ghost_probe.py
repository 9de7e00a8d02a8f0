"""recipes/ghost_probe.py: the put-back goal read off the Gaussians the memory removed."""
import sys

import pytest
import torch

sys.path.insert(0, "recipes")


def test_hue_class_of_shaded_palette_colours_and_grey():
    import ghost_probe

    from gm_rl.envs.tasks.put_back import PALETTE

    palette = torch.tensor([rgba[:3] for _, rgba in PALETTE])
    shaded = torch.cat([0.8 * palette, 0.5 * palette])  # the renderer's shading scales brightness
    assert ghost_probe.palette_hue_class(shaded, palette).tolist() == list(range(8)) * 2
    grey = torch.tensor([[0.5, 0.5, 0.5], [0.9, 0.88, 0.9]])
    assert ghost_probe.palette_hue_class(grey, palette).tolist() == [-1, -1]


def test_earliest_centre_takes_the_first_insertion_of_the_selected_and_ignores_a_stray():
    import ghost_probe

    mean = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [9.0, 9, 9], [1.0, 1, 0], [5.0, 5, 5]])
    t_created = torch.tensor([3, 3, 3, 3, 7, 0])
    select = torch.tensor([True, True, True, True, True, False])  # the earliest (t=0) one is not selected
    centre, n = ghost_probe.earliest_centre(mean, t_created, select)
    assert n == 4 and torch.allclose(centre, torch.tensor([0.1, 0, 0]))  # the stray at (9, 9, 9) moves no coordinate
    assert ghost_probe.earliest_centre(mean, t_created, torch.zeros(6, dtype=torch.bool)) == (None, 0)


def test_vanished_ghosts_have_no_live_gaussian_near():
    import ghost_probe

    ghosts = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
    live = torch.tensor([[1.01, 0, 0]])
    assert ghost_probe.vanished(ghosts, live, 0.03).tolist() == [True, False]
    assert ghost_probe.vanished(ghosts, live[:0], 0.03).tolist() == [True, True]


@pytest.mark.sim
def test_the_probe_refuses_demonstrations_of_another_task(tmp_path):
    import ghost_probe

    from gm_rl.data import collect_demos

    collect_demos(tmp_path / "hb", "GM-HiddenBin-v1", 1, num_subtasks=2, image_size=64, workers=0,
                  only_success=False, max_episode_steps=2, progress=False)
    with pytest.raises(ValueError, match="GM-PutBack-v1"):
        ghost_probe.main([str(tmp_path / "hb"), "--out", str(tmp_path)])


@pytest.mark.sim
def test_the_ghosts_of_a_real_put_back_lie_where_the_cube_was(tmp_path):
    """A whole expert episode of GM-PutBack-v1 (2 sub-tasks: the cube away, then back) recorded on the
    real simulator and replayed through the geometric write (nothing trained): at the put-back's first
    step the cube is on its marker, and its ghosts put it back within the task's 2.5 cm in xy."""
    import ghost_probe

    from gm_rl.data import collect_demos

    collect_demos(tmp_path / "pb", "GM-PutBack-v1", 1, num_subtasks=2, image_size=64, workers=0, progress=False)
    out = ghost_probe.main([str(tmp_path / "pb"), "--set", "memory.write_rule=geometric", "--set", "memory.capacity=4096",
                            "--out", str(tmp_path)])
    (row,) = out["rows"]
    assert row["subtask"] == 1 and row["ghosts"] > 0
    for rule in ("label", "colour"):
        assert row[f"{rule}_n"] > 0 and row[f"{rule}_xy_cm"] < ghost_probe.TOLERANCE_CM, row
    assert (tmp_path / "ghost_probe_GM-PutBack-v1.md").exists()
