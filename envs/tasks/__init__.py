"""The project's memory-dependent ``GM-`` tasks, one file per task; importing registers them."""
from gm_rl.envs.tasks import hidden_bin, put_back, sequence  # noqa: F401
