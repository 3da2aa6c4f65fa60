"""How every vadf object is built: from keyword arguments (the component's
table, exactly the keys of the vadf TOML table) or from the table at a key of
a vadf TOML config."""

from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Type, TypeVar

from . import _native

T = TypeVar("T", bound="Component")


class Component:
    """Base of the wrappers. ``_native_type``: the native class; ``_key``: the
    config key its table sits at by default; ``_takes``: which of the
    build arguments that are not table keys it accepts (``run_seed``: the
    run's seed, what ``seed = ...`` at a config's top level is; ``policy``:
    the policy's dims, a dict like a config's ``[policy]``)."""

    _native_type: Any = None
    _key: str = ""
    _takes: Sequence[str] = ()

    def __init__(
        self,
        kind: str,
        *,
        root: Optional[str] = None,
        run_seed: Optional[int] = None,
        policy: Optional[Dict[str, Any]] = None,
        **params: Any,
    ):
        """``params``: the table's keys; relative paths in it resolve against
        ``root`` (default: the working directory)."""
        extra = self._build_args(run_seed=run_seed, policy=policy)
        if root is not None:
            extra["root"] = str(Path(root))
        self._n = self._native_type(table={"kind": kind, **params}, **extra)

    @classmethod
    def from_config(
        cls: Type[T],
        config: str,
        key: Optional[str] = None,
        overrides: Sequence[str] = (),
        run_seed: Optional[int] = None,
    ) -> T:
        """The component at ``key`` of a vadf TOML config (its ``[policy]`` and
        ``seed`` too), after ``--set``-style ``overrides``
        (``["train.timestep_sampler.entropy_coef=1.0"]``)."""
        self = cls.__new__(cls)
        extra = self._build_args(run_seed=run_seed, policy=None)
        self._n = cls._native_type(
            config=str(config), key=key or cls._key, overrides=list(overrides), **extra
        )
        return self

    def _build_args(self, **given: Any) -> Dict[str, Any]:
        out = {}
        for name, value in given.items():
            if value is None:
                continue
            if name not in self._takes:
                raise TypeError(f"{type(self).__name__} does not take `{name}`")
            out["seed" if name == "run_seed" else name] = value
        return out

    @property
    def kind(self) -> str:
        """The plugin's name."""
        return self._n.kind

    def __repr__(self) -> str:
        return f"{type(self).__module__}.{type(self).__name__}({self.kind!r})"


def plugins():
    """``(kind, name, description)`` of every registered plugin."""
    return _native.plugins()


def seed_from(generator) -> Optional[int]:
    """A seed drawn from a ``torch.Generator`` (None for None), so that a
    caller's generator decides vadf's draws as it decides torch's."""
    if generator is None:
        return None
    import torch

    return int(torch.randint(0, 2**62, (1,), generator=generator).item())
