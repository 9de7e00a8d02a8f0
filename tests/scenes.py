"""Small synthetic multi-view RGB-D scenes for unit tests (no simulator): a table plane at z = 0
seen from cameras looking straight down, with optional boxes on it."""
import torch
from tensordict import TensorDict


def down_camera(height, width, eye=(0.0, 0.0, 1.0)):
    """OpenCV intrinsics [3,3] (90 degree fov) and cam2world [4,4] looking along -z from ``eye``."""
    k = torch.tensor([[width / 2, 0, width / 2], [0, height / 2, height / 2], [0, 0, 1.0]])
    c2w = torch.eye(4)
    c2w[:3, :3] = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    c2w[:3, 3] = torch.tensor(eye)
    return k, c2w


def scene(batch=1, views=2, size=32, boxes=((0.0, 0.0, 0.1, 0.08),), colors=((220, 30, 30),)):
    """TensorDict [batch] with ("obs", rgb|depth|segmentation|intrinsics|cam2world|proprio).

    ``proprio`` [batch, 25] is a Panda's layout (9 qpos, 9 qvel, TCP pose p + wxyz), all zero but
    the TCP, 0.3 m above the origin pointing down.

    ``boxes``: (x, y, height, half_size) in metres; box i has frame-local id i + 1, the table 0.
    """
    k, c2w = down_camera(size, size)
    v, u = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    rx, ry = (u - k[0, 2]) / k[0, 0], -(v - k[1, 2]) / k[1, 1]  # world direction per unit depth
    depth = torch.ones(size, size)
    seg = torch.zeros(size, size, dtype=torch.int64)
    rgb = torch.full((size, size, 3), 128, dtype=torch.uint8)
    for i, (x, y, h, half) in enumerate(boxes):
        d = 1.0 - h
        inside = ((rx * d - x).abs() < half) & ((ry * d - y).abs() < half)
        depth[inside] = d
        seg[inside] = i + 1
        rgb[inside] = torch.tensor(colors[i % len(colors)], dtype=torch.uint8)
    obs = dict(
        rgb=rgb.expand(batch, views, size, size, 3).clone(),
        depth=depth.expand(batch, views, size, size).clone(),
        segmentation=seg.expand(batch, views, size, size).clone(),
        intrinsics=k.expand(batch, views, 3, 3).clone(),
        cam2world=c2w.expand(batch, views, 4, 4).clone(),
        proprio=torch.cat([torch.zeros(18), torch.tensor([0.0, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0])]).expand(batch, 25).clone(),
    )
    return TensorDict({"obs": obs}, batch_size=[batch])
