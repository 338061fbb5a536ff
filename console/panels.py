"""The two panels: on the right the status block, the run controls and the control tabs;
on the left the telemetry plots and the side tabs (the event log, help).

The panel owns what sits above the tabs and hands each tab (`console.tabs`) the shared
`Controls` (the lock, validated callbacks, values put back); each tab builds, syncs and
refreshes itself.
"""

from __future__ import annotations

import viser

from console.controls import Controls, show_chosen
from console.plots import TelemetryPlots
from console.session import Pause, Reset, Resume, Session, SessionCommand, SetSpeed, StepOnce
from console.status import SPEEDS, render_status
from console.tabs import PanelActions, Tab, TabContext
from console.tabs.data import DataTab
from console.tabs.events import EventsTab
from console.tabs.help import HelpTab
from console.tabs.mission import MissionTab
from console.tabs.replay_tab import ReplayTab
from console.tabs.tuning_tab import TuningTab
from console.tabs.world import WorldTab
from sim.config import PRESETS, preset

RUN_COMMANDS: dict[str, SessionCommand] = {
    "Run": Resume(),
    "Pause": Pause(),
    "Step": StepOnce(),
    "Restart": Reset(),
}
RUN_OPTIONS = ("Pause", "Restart")  # what the run controls offer while running
PAUSED_OPTIONS = ("Run", "Step", "Restart")  # ... and while paused or stopped
TABS: tuple[type[Tab], ...] = (MissionTab, TuningTab, WorldTab, DataTab, ReplayTab)  # right
SIDE_TABS: tuple[type[Tab], ...] = (EventsTab, HelpTab)  # on the left, after the plots
PLOTS_WIDTH_PX = 320
CONTROLS_WIDTH_PX = 350


class ControlPanel:
    def __init__(
        self,
        gui: viser.GuiApi,
        controls: Controls,
        actions: PanelActions,
        session: Session,
    ) -> None:
        self.controls = controls
        base = session.scenario
        scenarios = {base.name: base} | {
            name: preset(name) for name in PRESETS if name != base.name
        }
        self._status_html = ""
        self.status = gui.add_html("")
        self._add_run_controls(gui)
        context = TabContext(gui, controls, actions, base, scenarios)
        group = gui.add_tab_group()
        # without icons: with them the five tabs take two rows in the panel's width
        self.tabs: list[Tab] = [self._add_tab(group, tab, context, icon=False) for tab in TABS]
        side = gui.add_panel()
        with side.add_tab("Telemetry", viser.Icon.CHART_LINE):
            self.plots = TelemetryPlots(gui, session)
        self.tabs += [self._add_tab(side, tab, context) for tab in SIDE_TABS]
        self.mission, self.tuning, self.world, self.data, self.replay, self.events, self.help = (
            self.tabs
        )
        gui.main_panel.dock_right()
        gui.main_panel.set_width(CONTROLS_WIDTH_PX)
        side.dock_left()
        side.set_width(PLOTS_WIDTH_PX)

    @staticmethod
    def _add_tab(
        group: viser.GuiTabGroupHandle | viser.PanelHandle,
        tab: type[Tab],
        context: TabContext,
        icon: bool = True,
    ) -> Tab:
        with group.add_tab(tab.title, tab.icon if icon else None):
            return tab(context)

    @property
    def param_handles(self) -> dict[str, viser.GuiInputHandle]:
        """The input of each params field, by dotted path."""
        return self.controls.param_handles

    def _add_run_controls(self, gui: viser.GuiApi) -> None:
        controls = self.controls
        run = gui.add_button_group(
            "Simulation",
            RUN_OPTIONS,
            hint="Pause or run the simulation, one 10 ms step while paused, or restart at "
            "t = 0 (a restart keeps the run or pause state)",
        )
        controls.on_click(run, controls.choice(run, tuple(RUN_COMMANDS), self._on_run))
        speed = gui.add_button_group("Speed ×1", tuple(SPEEDS), hint="Sim seconds per wall second")
        controls.on_click(speed, controls.choice(speed, tuple(SPEEDS), self._on_speed))
        self.run_group, self.speed_group = run, speed

    def _on_run(self, action: str) -> None:
        self.controls.submit(RUN_COMMANDS[action])

    def _on_speed(self, label: str) -> None:
        self.controls.submit(SetSpeed(SPEEDS[label]))

    # -- refreshing (loop thread) --------------------------------------------------------

    def sync(self, session: Session) -> None:
        """Show the session's params after a reset."""
        with self.controls.lock:
            self.controls.sync(session.params)
            for tab in self.tabs:
                tab.sync(session)

    def refresh(self, session: Session, status: str | None = None) -> None:
        """The status block (the session's, or `status`: a replayed moment's), then each tab."""
        status = status or render_status(session)
        if status != self._status_html:
            self.status.content = self._status_html = status
        options = RUN_OPTIONS if session.running else PAUSED_OPTIONS
        if self.run_group.options != options:
            self.run_group.options = options
        show_chosen(self.speed_group, "Speed", SPEEDS, session.speed)
        for tab in self.tabs:
            tab.refresh(session)
