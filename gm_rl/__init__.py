"""gm-rl: GaussMemory, a task-driven 3D Gaussian scene memory, on TorchRL and ManiSkill3."""
__version__ = "0.1.0"
