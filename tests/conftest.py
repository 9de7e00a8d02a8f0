import pytest

_ENVS = {}


def _cached_env(env_id, cameras, image_size, **kwargs):
    from gm_rl.envs import make_env

    key = (env_id, cameras, image_size, tuple(sorted(kwargs.items())))
    if key not in _ENVS:
        _ENVS[key] = make_env(env_id, cameras=cameras, image_size=image_size, **kwargs)
    return _ENVS[key]


@pytest.fixture(scope="session")
def cached_env():
    """``cached_env(env_id, cameras, image_size, **kw)``: one real ManiSkill env per argument set,
    shared by the tests of a session (the first env of a process costs seconds of renderer start-up).
    Tests that reset it must not rely on state left by another test."""
    yield _cached_env
    for env in _ENVS.values():
        env.close()
    _ENVS.clear()
