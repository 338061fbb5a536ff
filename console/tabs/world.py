"""World tab: the ocean current, the USBL and the other localisation sensors, and the vehicle
model error."""

from __future__ import annotations

import viser

from console.session import ChangeParams
from console.tabs import Tab, TabContext
from console.tuning import (
    CURRENT,
    LOCALISATION_NAMES,
    LOCALISATION_SLIDERS,
    LOCALISATIONS,
    MODEL_SLIDERS,
    USBL_MODELS,
    USBL_SLIDERS,
)


class WorldTab(Tab):
    title = "World"
    icon = viser.Icon.RIPPLE

    def __init__(self, context: TabContext) -> None:
        super().__init__(context)
        gui, controls = self.gui, self.controls
        with gui.add_folder("Ocean current"):
            controls.vector(
                "current",
                CURRENT,
                lambda p: p.current.v_n,
                lambda v: controls.submit(ChangeParams({"current.v_n": v})),
            )
        with gui.add_folder("USBL"):
            controls.param_choice(
                "Sensor model",
                "sensors.usbl_model",
                USBL_MODELS,
                "paper: Gaussian noise σ per axis every fix interval (Sec. VI); realistic: "
                "range, bearing and elevation noise, a blind cone, dropouts and delay",
            )
            controls.param_sliders(USBL_SLIDERS)
        with gui.add_folder("Localisation"):
            controls.param_choice(
                "Locate the diver by",
                "sensors.localisation",
                LOCALISATIONS,
                "USBL: the AUV's USBL (above); LBL: seabed transponders; range only: the "
                "modem's range (orbit the diver to observe it); camera: the AUV's camera "
                "(face the diver to keep it in view). Figures: docs/sensors.md",
                LOCALISATION_NAMES,
            )
            controls.param_sliders(LOCALISATION_SLIDERS)
        with gui.add_folder("Vehicle model"):
            controls.param_sliders(MODEL_SLIDERS)
