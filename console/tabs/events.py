"""Events tab: the session's event log, newest first, with its download."""

from __future__ import annotations

import viser

from console.session import Session
from console.status import EVENTS_SHOWN, render_events
from console.tabs import Tab, TabContext


class EventsTab(Tab):
    title = "Events"
    icon = viser.Icon.LIST_DETAILS

    def __init__(self, context: TabContext) -> None:
        super().__init__(context)
        self._html = ""
        self.log = self.gui.add_html(render_events([]))
        button = self.gui.add_button(
            "Download event log (CSV)",
            icon=viser.Icon.DOWNLOAD,
            hint="Every event of this run: sim time, kind and text",
        )
        button.on_click(lambda event: self.actions.download("events", event.client))

    def refresh(self, session: Session) -> None:
        kept = list(session.events)
        shown = kept[-EVENTS_SHOWN:]
        events = render_events(shown, len(kept) - len(shown), session.events_not_kept)
        if events != self._html:
            self.log.content = self._html = events
