"""One small generic registry for suites, policies and perturbations.

Built-ins are declared as entry points in tlcbench's own pyproject, exactly as a plugin package declares its own, and
loaded lazily on first lookup; a decorator registers a class at run time (scripts, notebooks)::

    POLICIES = Registry("policy", "tlcbench.policies")

    @POLICIES.register("my_policy")
    class MyPolicy: ...

    POLICIES.get("my_polcy")  # UnknownNameError: unknown policy 'my_polcy'; did you mean 'my_policy'? valid: ...
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points
from typing import TYPE_CHECKING, Any, cast

from tlcbench.bench.core.errors import PluginLoadError, UnknownNameError, closest_first

if TYPE_CHECKING:
    from tlcbench.bench.suites.protocol import Suite
    from tlcbench.perturbations.base import Perturbation
    from tlcbench.policies.base import Policy, PolicyFactory

__all__ = ["PERTURBATIONS", "POLICIES", "SUITES", "PluginLoadError", "Registry", "UnknownNameError", "build_policy",
           "closest_first"]  # fmt: skip


class Registry[T]:
    """Name -> object, filled from an entry-point group on first use and by `register`."""

    def __init__(self, kind: str, group: str) -> None:
        self.kind = kind
        self.group = group
        self._loaded: dict[str, T] = {}
        self._entry_points: dict[str, EntryPoint] | None = None

    def _declared(self) -> dict[str, EntryPoint]:
        if self._entry_points is None:
            self._entry_points = {ep.name: ep for ep in entry_points(group=self.group)}
        return self._entry_points

    def register(self, name: str) -> Callable[[T], T]:
        def decorate(obj: T) -> T:
            self._loaded[name] = obj
            return obj

        return decorate

    def names(self) -> list[str]:
        return sorted(set(self._declared()) | set(self._loaded))

    def __contains__(self, name: str) -> bool:
        return name in self._loaded or name in self._declared()

    def get(self, name: str) -> T:
        if name in self._loaded:
            return self._loaded[name]
        entry = self._declared().get(name)
        if entry is None:
            raise UnknownNameError(self.kind, name, self.names())
        try:
            obj = entry.load()
        except Exception as exc:  # a broken plugin must name itself, not crash the CLI with a traceback
            raise PluginLoadError(f"{self.kind} '{name}' ({entry.value}) failed to import: {exc}") from exc
        self._loaded[name] = obj
        return cast("T", obj)  # what an entry point declares is taken on trust, as its plugin states it

    def check(self, name: str) -> None:
        """Raise UnknownNameError unless `name` is known (without importing it)."""
        if name not in self:
            raise UnknownNameError(self.kind, name, self.names())


SUITES: Registry[Suite] = Registry("suite", "tlcbench.suites")
POLICIES: Registry[PolicyFactory] = Registry("policy", "tlcbench.policies")
PERTURBATIONS: Registry[type[Perturbation]] = Registry("perturbation", "tlcbench.perturbations")


def build_policy(name: str, checkpoint: str | None = None, **options: Any) -> Policy:
    """Instantiate a policy of the POLICIES registry (UnknownNameError, PluginLoadError; the policy's own errors)."""
    return POLICIES.get(name)(checkpoint=checkpoint, **options)
