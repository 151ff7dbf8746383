"""Test-only providers for failure cases, registered the way a plugin registers them."""

from __future__ import annotations

import numpy as np

from dynfilter import Option, Provider, hookimpl
from dynfilter.config import build_provider
from dynfilter.plugins import Registry, plugin_manager


class InterruptingSensor:
    """The simulated corridor, raising ``error`` when frame ``fail_at`` is requested."""

    def __init__(self, *, fail_at: int, error: str, preset: str):
        self.inner = build_provider("sensor", "simulated-corridor", preset=preset)
        self.fail_at, self.error = fail_at, error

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
        return [
            Provider(
                "sensor",
                "interrupting-corridor",
                InterruptingSensor,
                "test only",
                (
                    Option("fail_at", int, 3, "frame index to fail at"),
                    Option("error", str, "interrupt", "interrupt or exception"),
                    Option("preset", str, "continuous", "simulator preset"),
                ),
            )
        ]


def registry_with_test_plugins() -> Registry:
    manager = plugin_manager()
    manager.register(_TestPlugin(), name="dynfilter-tests")
    return Registry(manager)


def removed_equal(a: dict, b: dict) -> bool:
    return sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)
