"""What every tab builds its inputs with: validated callbacks and values put back.

Every callback validates and clamps what the browser sent (`console.tuning`) and only
queues commands: a control never touches the simulation. Values shown come from the
session's params; after a reset `sync` writes them back.

viser runs callbacks on a thread pool: one lock serializes them (and `sync`), and each
reads its handle's value inside the lock, so the latest value is the one submitted last.
A value written by the panel itself runs no callback: a thread-local flag marks the
writing thread only, so an operator's change arriving meanwhile is never dropped.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

import viser

from console.session import ChangeParams, SessionCommand
from console.tuning import Bounded, ParamSlider, PolarVector
from sim.params import SimParams

Vec3 = tuple[float, float, float]


def show_chosen(group: viser.GuiButtonGroupHandle, name: str, labels: dict[str, float],
                value: float) -> None:  # fmt: skip
    """`group`'s label with the option in force ("Speed ×2"): viser's button groups light
    none of their buttons."""
    chosen = next((label for label, v in labels.items() if v == value), f"{value:g}")
    if group.label != (label := f"{name} ×{chosen}"):
        group.label = label


def param_value(params: SimParams, path: str) -> Any:
    """The value of a dotted-path field (an enum as its value)."""
    value = functools.reduce(getattr, path.split("."), params)
    return value.value if isinstance(value, Enum) else value


@dataclass
class VectorControl:
    """Three sliders entering one vector (speed, direction, vertical)."""

    spec: PolarVector
    handles: tuple[viser.GuiInputHandle, ...]
    last: list[float]  # the values last accepted, shown again when a bad value arrives
    source: Callable[[SimParams], Vec3]  # where a reset finds the vector in the params


class Controls:
    """The inputs of one control panel: the GUI they are added to, the commands they
    submit, and the params each one shows (put back by `sync` after a reset)."""

    def __init__(
        self,
        gui: viser.GuiApi,
        submit: Callable[[SessionCommand], None],
        params: Callable[[], SimParams],
        tell: Callable[[str], None] = lambda text: None,
    ) -> None:
        self.gui = gui
        self.submit = submit
        self.params = params  # the session's current params (read only)
        self.tell = tell  # the operator is told of a typed value not taken as typed
        self.param_handles: dict[str, viser.GuiInputHandle] = {}
        self.shown_as: dict[str, dict[str, str]] = {}  # a dropdown's value -> the name shown
        self.vectors: dict[str, VectorControl] = {}
        self.lock = threading.RLock()  # callbacks may write values that run callbacks
        self.writing = threading.local()  # .active: this thread is putting a value back

    # -- adding inputs -------------------------------------------------------------------

    def param_sliders(self, sliders: tuple[ParamSlider, ...]) -> None:
        """One slider per spec, each changing its params field in the running sim."""
        params = self.params()
        for spec in sliders:
            value = spec.clamp(param_value(params, spec.path))
            handle = self.gui.add_slider(
                spec.label,
                spec.lo,
                spec.hi,
                spec.step,
                spec.lo if value is None else value,
                hint=spec.hint,
            )
            self.on_update(handle, self._param_callback(spec, handle))
            self.param_handles[spec.path] = handle

    def param_choice(
        self,
        label: str,
        path: str,
        options: tuple[str, ...],
        hint: str,
        names: Mapping[str, str] | None = None,
    ) -> None:
        """A dropdown of an enum field's values, each shown by its name in `names` if it has
        one there (a scenario file's value otherwise)."""
        shown = {value: (names or {}).get(value, value) for value in options}
        value_of = {name: value for value, name in shown.items()}
        self.shown_as[path] = shown
        handle = self.gui.add_dropdown(
            label, tuple(shown.values()), initial_value=self.shown(path, self.params()), hint=hint
        )

        def on_update() -> None:
            if handle.value in value_of:
                self.submit(ChangeParams({path: value_of[handle.value]}))
            else:
                self.put_back(handle, self.shown(path, self.params()))

        self.on_update(handle, on_update)
        self.param_handles[path] = handle

    def shown(self, path: str, params: SimParams) -> object:
        """What the input of `path` shows for `params`: its value, or that value's name."""
        value = param_value(params, path)
        return self.shown_as.get(path, {}).get(value, value)

    def vector(
        self,
        key: str,
        spec: PolarVector,
        source: Callable[[SimParams], Vec3],
        on_change: Callable[[Vec3], None],
    ) -> VectorControl:
        """Speed, direction and vertical sliders entering one NED vector."""
        bounds = (spec.speed, spec.direction, spec.vertical)
        shown = spec.from_ned(source(self.params()))
        vector = VectorControl(
            spec,
            tuple(
                self.gui.add_slider(b.label, b.lo, b.hi, b.step, v, hint=b.hint)
                for b, v in zip(bounds, shown, strict=True)
            ),
            list(shown),
            source,
        )
        self.vectors[key] = vector

        def on_update() -> None:
            values = [
                self.accepted(b, h, lambda i=i: vector.last[i])
                for i, (b, h) in enumerate(zip(bounds, vector.handles, strict=True))
            ]
            v = spec.to_ned(*values)
            if v is not None:
                vector.last[:] = values
                on_change(v)

        for handle in vector.handles:
            self.on_update(handle, on_update)
        return vector

    def dropdown(
        self,
        label: str,
        options: tuple[str, ...],
        on_choice: Callable[[str], None],
        hint: str,
        initial: str | None = None,
    ) -> viser.GuiDropdownHandle:
        """A dropdown calling `on_choice` with each valid choice (others are put back)."""
        handle = self.gui.add_dropdown(label, options, initial_value=initial, hint=hint)
        self.on_update(handle, self.choice(handle, options, on_choice))
        return handle

    def choice(
        self,
        handle: viser.GuiInputHandle,
        options: tuple[str, ...],
        on_choice: Callable[[str], None],
    ) -> Callable[[], None]:
        """A callback taking `handle`'s value if it is one of `options`, or of the
        handle's options as the server set them since (else putting back the last one
        taken)."""
        last = [handle.value]

        def on_update() -> None:
            if handle.value in options or handle.value in getattr(handle, "options", ()):
                last[0] = handle.value
                on_choice(handle.value)
            else:
                self.put_back(handle, last[0])

        return on_update

    # -- callbacks -----------------------------------------------------------------------

    def on_update(self, handle: viser.GuiInputHandle, callback: Callable[[], None]) -> None:
        """Run `callback` when the browser (or a test) changes the value."""
        handle.on_update(self.serialized(callback))

    def on_click(self, button: viser.GuiButtonHandle, callback: Callable[[], None]) -> None:
        button.on_click(self.serialized(callback))

    def serialized(self, callback: Callable[[], None]) -> Callable[[object], None]:
        """An event handler running `callback` under the lock; not when the panel itself
        puts a value back."""

        def handler(_: object) -> None:
            if getattr(self.writing, "active", False):
                return
            with self.lock:
                callback()

        return handler

    def _param_callback(
        self, spec: ParamSlider, handle: viser.GuiInputHandle
    ) -> Callable[[], None]:
        def on_update() -> None:
            value = self.accepted(spec, handle, lambda: param_value(self.params(), spec.path))
            if value is not None:
                self.submit(ChangeParams({spec.path: value}))

        return on_update

    def accepted(
        self, spec: Bounded, handle: viser.GuiInputHandle, fallback: Callable[[], object]
    ) -> float | None:
        """The handle's value clamped to spec (written back if it changed), or None after
        putting back `fallback()` when the value is not a number; either is told."""
        typed, value = handle.value, spec.clamp(handle.value)
        kept = fallback() if value is None else value
        if kept != typed:
            self.put_back(handle, kept)
            self.tell(spec.refusal(typed, f"{kept:g}"))
        return value

    def put_back(self, handle: viser.GuiInputHandle, value: object) -> None:
        """Show `value` without treating it as an operator's change."""
        self.writing.active = True
        try:
            handle.value = value
        finally:
            self.writing.active = False

    # -- after a reset (loop thread, under the lock) -------------------------------------

    def sync(self, params: SimParams) -> None:
        """Show `params` in every param input and vector."""
        for path, handle in self.param_handles.items():
            self.put_back(handle, self.shown(path, params))
        for vector in self.vectors.values():
            vector.last[:] = vector.spec.from_ned(vector.source(params))
            for handle, value in zip(vector.handles, vector.last, strict=True):
                self.put_back(handle, value)
