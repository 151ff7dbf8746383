"""Test-only providers for failure cases, registered the way a plugin registers them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.api import Provider, build_provider, hookimpl, option
from dynfilter.plugins import Registry, plugin_manager


@dataclass(frozen=True)
class InterruptingParams:
    fail_at: int = option(3, "frame index to fail at")
    error: str = option("interrupt", "interrupt or exception")
    preset: str = option("continuous", "simulator preset")


class InterruptingSensor:
    """The simulated corridor, raising ``error`` when frame ``fail_at`` is requested."""

    def __init__(self, params: InterruptingParams):
        self.inner = build_provider("sensor", "simulated-corridor", preset=params.preset)
        self.fail_at, self.error = params.fail_at, params.error

    def __len__(self):
        return len(self.inner)

    def static_map(self):
        return self.inner.static_map()

    def frames(self):
        for frame in self.inner.frames():
            if frame.index == self.fail_at:
                raise KeyboardInterrupt() if self.error == "interrupt" else RuntimeError("sensor broke")
            yield frame


class TamperingObserver:
    """An observer that tries to change the data it is shown."""

    def __init__(self):
        self.errors: list[str] = []

    @hookimpl
    def dynfilter_frame_done(self, run, result):
        for name, array in [("points", result.frame.points), ("kept", result.kept), ("pose", result.pose)]:
            try:
                array[...] = 0
            except ValueError as error:
                self.errors.append(f"{name}: {error}")


class _TestPlugin:
    @hookimpl
    def dynfilter_providers(self):
        return [Provider("sensor", "interrupting-corridor", InterruptingSensor, "test only", InterruptingParams)]


def registry_with_test_plugins() -> Registry:
    manager = plugin_manager()
    manager.register(_TestPlugin(), name="dynfilter-tests")
    return Registry(manager)


def removed_equal(a: dict, b: dict) -> bool:
    return sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)
