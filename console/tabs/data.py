"""Data tab: the scenario (presets, reset, save and load a scenario file) and the
downloads of the run.

"Load scenario" takes a TOML, JSON or YAML scenario file (or a metrics JSON, whose
`scenario` it reads) of at most UPLOAD_MAX_BYTES; the console's upload gate
(`console.inbound.accept_uploads`) refuses any other upload. A bad file changes nothing
and is answered with every bad field; a good one starts the session again from it."""

from __future__ import annotations

import html
from pathlib import PurePath

import viser

from console.inbound import accept_uploads
from console.session import Reset, Session
from console.tabs import Tab, TabContext
from sim.config import ConfigError, Scenario, load_text

UPLOAD_MAX_BYTES = 1_000_000
UPLOAD_FORMATS = (".toml", ".json", ".yaml", ".yml")


def describe(scenario: Scenario) -> str:
    return f"**{scenario.name}**: {scenario.description}"


class DataTab(Tab):
    title = "Data"
    icon = viser.Icon.DEVICE_FLOPPY

    def __init__(self, context: TabContext) -> None:
        super().__init__(context)
        gui, controls = self.gui, self.controls
        self.scenarios = context.scenarios
        self.chosen = context.base.name
        self.download_buttons: list[viser.GuiButtonHandle] = []
        with gui.add_folder("Scenario"):
            self.scenario_choice = controls.dropdown(
                "Preset",
                tuple(self.scenarios),
                self._on_scenario,
                "Start again at t = 0 with a preset's settings",
                initial=self.chosen,
            )
            self.description = gui.add_markdown(describe(context.base))
            reset = gui.add_button(
                "Reset to defaults",
                icon=viser.Icon.RESTORE,
                hint="Start again at t = 0 with the chosen preset's settings (undoes tuning)",
            )
            controls.on_click(reset, lambda: controls.submit(Reset(self.scenarios[self.chosen])))
        with gui.add_folder("Scenario file"):
            self._download_button(
                "Save scenario (TOML)",
                viser.Icon.DEVICE_FLOPPY,
                "scenario",
                "This session's settings (gains, World tab, r_safe, alarms) as a scenario "
                "file for auv-sim run --scenario, auv-console --scenario or Load scenario",
            )
            upload = gui.add_upload_button(
                "Load scenario",
                icon=viser.Icon.UPLOAD,
                mime_type=",".join(UPLOAD_FORMATS),
                hint="A scenario file (TOML, JSON or YAML, at most 1 MB): the session "
                "starts again from it; a bad file changes nothing and says why",
            )
            accept_uploads(upload, max_bytes=UPLOAD_MAX_BYTES)
            upload.on_upload(controls.serialized(lambda: self._on_upload(upload.value)))
            self.load_result = gui.add_html("")
        with gui.add_folder("Recording"):
            self._download_button(
                "Download log (CSV)",
                viser.Icon.FILE_SPREADSHEET,
                "csv",
                "Every logged signal of this run (10 Hz) with units in the header",
            )
            self._download_button(
                "Download metrics (JSON)",
                viser.Icon.REPORT_ANALYTICS,
                "metrics",
                "The run's metrics (range error, convergence, saturation) and its settings",
            )
            self._download_button(
                "Download recording (MCAP)",
                viser.Icon.MOVIE,
                "mcap",
                "The run's 3D scene, signals and events for Foxglove or Lichtblick"
                " (layout: docs/foxglove-layout.json)",
            )
            self._download_button(
                "Download replay (HTML)",
                viser.Icon.PLAYER_PLAY,
                "html",
                "One page that replays the 3D scene of the last 10 minutes with a timeline,"
                " offline from the file (no server needed)",
            )

    def _download_button(self, label: str, icon: str, kind: str, hint: str) -> None:
        button = self.gui.add_button(label, icon=icon, hint=hint)
        self.download_buttons.append(button)  # a presenter's viewers may press them too
        # a download waits for the loop thread: outside the lock, which `sync` takes there
        button.on_click(lambda event: self.actions.download(kind, event.client))

    def _on_upload(self, file: object) -> None:
        name = str(getattr(file, "name", ""))
        content = getattr(file, "content", b"")
        suffix = PurePath(name).suffix.lower()
        if suffix not in UPLOAD_FORMATS or not isinstance(content, bytes):
            allowed = ", ".join(UPLOAD_FORMATS)
            self._show_load(f"{html.escape(name)}: not a scenario file ({allowed})", [], ok=False)
            return
        try:
            scenario = load_text(content, suffix, name)
        except ConfigError as error:
            self._show_load(
                f"{html.escape(name)} was not loaded: nothing changed.", error.problems, ok=False
            )
            return
        self.scenarios[scenario.name] = scenario
        self.chosen = scenario.name
        self.scenario_choice.options = tuple(self.scenarios)
        self.controls.put_back(self.scenario_choice, scenario.name)
        self.controls.submit(Reset(scenario))
        self._show_load(
            f"Loaded {html.escape(name)}: scenario {html.escape(scenario.name)}, from t = 0.",
            [],
            ok=True,
        )

    def _show_load(self, text: str, problems: list[str], ok: bool) -> None:
        color = "#2fbf71" if ok else "#ff4d4f"
        rows = "".join(f"<li>{html.escape(p)}</li>" for p in problems)
        self.load_result.content = (
            f"<div style='font-family:Inter,Helvetica,sans-serif;font-size:12px;"
            f"padding:6px 8px;border-radius:6px;border:1px solid {color};"
            f"background:{color}1f;color:#e8edf1'>{text}"
            + (f"<ul style='margin:4px 0 0 16px;padding:0'>{rows}</ul>" if rows else "")
            + "</div>"
        )

    def _on_scenario(self, name: str) -> None:
        self.chosen = name
        self.controls.submit(Reset(self.scenarios[name]))

    def sync(self, session: Session) -> None:
        self.description.content = describe(session.scenario)
