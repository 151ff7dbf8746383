"""Plugin discovery and the provider registry, on pluggy.

Plugins come from the ``dynfilter`` entry-point group (built-ins included: they
register exactly as a third-party package would) and from the core's own
plugin modules (the removal strategies). Each provider is known by its kind and
name; two providers of one kind and name are an error naming both distributions.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import pluggy

from . import hookspecs
from .errors import UserError, did_you_mean
from .providers import KINDS, Provider

__all__ = ["Registered", "Registry", "load_registry", "plugin_manager"]

#: Core modules that are plugins of their own (they live in the core, so they
#: are registered directly rather than through an entry point).
CORE_PLUGIN_MODULES = ("dynfilter.baselines", "dynfilter.removal")


@dataclass(frozen=True)
class Registered:
    """A provider with the distribution it came from."""

    provider: Provider
    distribution: str
    version: str
    plugin_name: str

    @property
    def kind(self) -> str:
        return self.provider.kind

    @property
    def name(self) -> str:
        return self.provider.name

    def describe(self) -> dict:
        return {"name": self.name, "distribution": self.distribution, "version": self.version}


class Registry:
    """Every provider known to a plugin manager, by kind and name."""

    def __init__(self, manager: pluggy.PluginManager):
        self.manager = manager
        self._by_key: dict[tuple[str, str], Registered] = {}
        distributions = {plugin: dist for plugin, dist in manager.list_plugin_distinfo()}
        core_version = _core_version()
        for impl in manager.hook.dynfilter_providers.get_hookimpls():
            dist = distributions.get(impl.plugin)
            dist_name = dist.project_name if dist is not None else "dynfilter"
            dist_version = dist.version if dist is not None else core_version
            try:
                providers = impl.function() or []
            except TypeError as error:  # e.g. a params class that is not an option() dataclass
                raise UserError(
                    f"plugin {impl.plugin_name!r} from distribution {dist_name!r} {dist_version}: "
                    f"its dynfilter_providers() failed: {error}; fix or uninstall the plugin"
                ) from error
            for provider in providers:
                self._add(Registered(provider, dist_name, dist_version, impl.plugin_name))

    def _add(self, entry: Registered) -> None:
        if entry.kind not in KINDS:
            raise UserError(
                f"plugin {entry.plugin_name!r} from distribution {entry.distribution!r} "
                f"declares a provider of unknown kind {entry.kind!r} (kinds: {', '.join(KINDS)})"
            )
        problem = entry.provider.signature_problem()
        if problem is not None:
            raise UserError(
                f"{entry.kind} {entry.name!r} of plugin {entry.plugin_name!r} from distribution "
                f"{entry.distribution!r} {entry.version}: {problem}; fix or uninstall the plugin"
            )
        key = (entry.kind, entry.name)
        if key in self._by_key:
            other = self._by_key[key]
            raise UserError(
                f"two {entry.kind} providers are named {entry.name!r}: one from distribution "
                f"{other.distribution!r} {other.version} (plugin {other.plugin_name!r}), one from "
                f"distribution {entry.distribution!r} {entry.version} (plugin {entry.plugin_name!r}); "
                f"uninstall one of them"
            )
        self._by_key[key] = entry

    def names(self, kind: str) -> list[str]:
        return sorted(name for k, name in self._by_key if k == kind)

    def all(self) -> list[Registered]:
        return sorted(self._by_key.values(), key=lambda e: (KINDS.index(e.kind), e.name))

    def get(self, kind: str, name: str) -> Registered:
        try:
            return self._by_key[(kind, name)]
        except KeyError:
            names = self.names(kind)
            raise UserError(
                f"unknown {kind} {name!r}{did_you_mean(name, names)}; available: {', '.join(names) or 'none'}"
            ) from None


def plugin_manager() -> pluggy.PluginManager:
    """A fresh plugin manager with the hookspecs, the core plugins and every entry point loaded."""
    import importlib

    manager = pluggy.PluginManager(hookspecs.PROJECT_NAME)
    manager.add_hookspecs(hookspecs)
    for module_name in CORE_PLUGIN_MODULES:
        manager.register(importlib.import_module(module_name), name=module_name)
    try:
        manager.load_setuptools_entrypoints(hookspecs.PROJECT_NAME)
    except ImportError as error:
        raise UserError(f"a dynfilter plugin failed to import: {error}") from error
    return manager


@lru_cache(maxsize=1)
def load_registry() -> Registry:
    """The registry of the installed plugins (cached for the process)."""
    return Registry(plugin_manager())


def _core_version() -> str:
    from . import __version__

    return __version__
