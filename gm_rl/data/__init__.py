"""Demonstration datasets: ``collect_demos`` writes expert episodes, ``DemoDataset`` loads them."""
from gm_rl.data.demos import (
    CorruptEpisodeError,
    DemoDataset,
    collect_demos,
    expert_policy,
    random_policy,
    record_episode,
    write_episode,
)

__all__ = [
    "CorruptEpisodeError",
    "DemoDataset",
    "collect_demos",
    "expert_policy",
    "random_policy",
    "record_episode",
    "write_episode",
]
