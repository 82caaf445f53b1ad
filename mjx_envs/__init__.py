"""LIBERO on MuJoCo MJX. ``mjx_envs.make(suite, task, num_worlds, image_size, render)`` builds a
batched env (``mjx_envs.env``); submodules import lazily so ``mjx_envs.sources`` etc. stay light."""

__all__ = ["make", "LiberoEnv", "State", "EpisodeProtocol", "run_episode"]


def __getattr__(name):
    if name in __all__:
        from mjx_envs import env as _env

        return getattr(_env, name)
    raise AttributeError(f"module 'mjx_envs' has no attribute {name!r}")
