"""VADF from Python: ALN (``vadf.aln``), HVTS (``vadf.hvts``), vadf policies
(``vadf.Policy``), noise schedulers (``vadf.noise``), datasets (``vadf.data``)
and robots (``vadf.Robot``; the native sim as gymnasium environments,
``vadf.envs``), all on the caller's torch tensors, without copies.

Every object is built from a component table, the same one a vadf TOML
config holds: as keyword arguments (``vadf.aln.TimestepSampler("aln",
num_train_timesteps=100)``) or from a config file
(``TimestepSampler.from_config("demo.toml")``). Errors are ``vadf.VadfError``
subclasses with the messages the ``vadf`` binary prints.
"""

import torch as _torch

# The extension links the libtorch of exactly this torch (tch 0.26's).
TORCH_VERSION = "2.13.0"
if _torch.__version__.split("+")[0] != TORCH_VERSION:
    raise ImportError(
        f"vadf needs torch=={TORCH_VERSION} (the libtorch it was built against, tch 0.26's); "
        f"this environment has torch {_torch.__version__}: pip install torch=={TORCH_VERSION}"
    )

from . import _native  # noqa: E402
from ._native import (  # noqa: E402,F401
    ConfigError,
    InvalidError,
    IoError,
    PanickedError,
    PluginError,
    PluginRefusedError,
    ResumeError,
    ShapeError,
    TorchError,
    UnknownPluginError,
    VadfError,
)
from ._components import Component, plugins  # noqa: E402,F401
from . import aln, data, hvts, noise  # noqa: E402,F401
from .policy import Policy  # noqa: E402,F401
from .robot import Robot  # noqa: E402,F401

__version__ = _native.__version__

try:  # gymnasium is optional: `vadf.envs` registers the sim when it is there
    from . import envs  # noqa: F401

    envs.register()
except ImportError as _e:  # pragma: no cover - depends on the environment
    if "gymnasium" not in str(_e):
        raise
