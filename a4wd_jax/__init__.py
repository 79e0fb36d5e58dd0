"""a4wd_jax: a JAX-native trainer for an active four-wheel-drive racecar.

Layers (imports point downward only):

* physics: :mod:`a4wd_jax.tire`, :mod:`a4wd_jax.powertrain`, :mod:`a4wd_jax.dynamics`,
  :mod:`a4wd_jax.cars` (pure JAX, no learning imports);
* geometry: :mod:`a4wd_jax.track`, :mod:`a4wd_jax.lidar`;
* environment, learning and analysis build on those.
"""

from a4wd_jax import quiet as _quiet

__version__ = "0.1.0"

_quiet.install()  # brax's optional MuJoCo-warp import prints two lines: not those


def __getattr__(name: str):
    # Lazy, so that importing the physics modules (a4wd_jax.cars, ...) loads no brax.
    if name == "make_env":
        from a4wd_jax.env import make_env

        return make_env
    raise AttributeError(f"module 'a4wd_jax' has no attribute {name!r}")
