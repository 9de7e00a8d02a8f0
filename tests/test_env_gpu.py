"""ManiSkill's GPU sim batched inside one env. Needs CUDA: run with ``pytest -m gpu`` on a GPU machine."""
import pytest
import torch

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]


def test_gpu_sim_batches_envs_with_partial_reset():
    from torchrl.envs.utils import check_env_specs

    from gm_rl.envs import make_env

    env = make_env("PickCube-v1", num_envs=4, sim_backend="gpu", cameras="three_view", image_size=64, seed=0)
    assert env.batch_size == (4,)
    check_env_specs(env)
    td = env.reset()
    assert td["obs", "rgb"].shape == (4, 3, 64, 64, 3) and td["obs", "rgb"].is_cuda
    poses = td["privileged", "object_pose"]
    assert not torch.allclose(poses[0], poses[1])
    for _ in range(3):
        td = env.rand_step(td)["next"]
    before = td["obs", "proprio"].clone()
    td.set("_reset", torch.tensor([[True], [False], [False], [True]], device=td.device))
    out = env.reset(td)
    torch.testing.assert_close(out["obs", "proprio"][1:3], before[1:3])
    assert not torch.allclose(out["obs", "proprio"][0], before[0])
    env.close()
