"""Help tab: what the modes, gestures, scene symbols, plots and sliders mean, and the paper."""

from __future__ import annotations

import viser

from console.scene import AUV_SCALE, MODEL_SCALE
from console.tabs import Tab, TabContext

HELP = f"""
**Cooperation modes** (paper, Sec. III-A). Position and heading are chosen apart; the
status block names the active pair in words.

- **R1 · Follow me**: the AUV follows the diver on the circle of radius r_safe around the
  diver *estimate* (moving path following, eqs. 11-17; γ moves along the circle).
- **R2 · Stay here**: hold the position the AUV had when the gesture came.
- **R2 · Go to site**: go to the mission site (red marker) and hold there.
- **R3 · OK**: the paper's Sec. VI schedule: point along the approach while far from
  p_d(γ), then face the mission site once within near_distance.
- **R3 · Look at me / Point to site / Lead the way**: face the diver, face the site, or
  point along the track over ground, whatever the position mode.

**Scene** (NED: north, east, depth down; AUV drawn ×{AUV_SCALE:g}, diver ×{MODEL_SCALE:g}).
Orange: the AUV and its trail, with its body axes (x forward, y right, z down). White:
the diver and its trail. Teal: the diver estimate of the Kalman filter (eqs. 5-8) and its
3σ ellipsoid. Yellow circle: the path at r_safe; yellow sphere p_d(γ): the point the AUV
is driven to. Purple sphere p_d(γ_d): the path point nearest the site (in R2, the goal).
Pink dots: USBL fixes (or LBL / camera fixes), fading with age. Green: the sensor of
another localisation (World tab): the LBL transponders on the seabed, the camera's view
from the AUV (field of view out to the visibility), or the ring of the last modem range
round the AUV (range-only; "range geometry: poor" when the AUV does not move round the
diver enough). The path is an ellipse, and turns with the diver, when the Tuning tab's
path choices say so. Arrows at the AUV: the true current (cyan) and
the observer's estimate (orange). The arrows beside the diver and the site are drag
handles: drag them to move the diver or the site.

**Plots** (the last 60 s: the x axis is seconds ago, now at the right). Range to the diver
against r_safe; distance to the R2 goal (R2 only); path error |e_p| (eq. 13, R1 only);
γ − γ_d, how far p_d(γ) is from the point nearest the site (R1 only); attitude error
|R_e|, the angle of R_e (eq. 21); current estimate error |V̂_c − V_c| (the observer);
diver estimate error north and east with its ±3σ band; with the imm tracker the
manoeuvre model's probability, with the adaptive one its estimate of the fixes' noise σ
(R̂ = σ² per axis).

**Sliders**. Tuning: the outer-loop gains k_p, λ_p, k_γ, ρ_γ, k_γ̃ (eqs. 16-17), the attitude
gain k_ω (eq. 25), the inner loop's bandwidth (eq. 29), the current observer's gains;
r_safe; the alarm thresholds. World: the ocean current (speed, direction it flows
towards, vertical), the USBL (model, fix interval, noise, dropouts) and the model error.
Every value is checked and clamped by the server; the event log records each change.

**Run controls**. Pause/Run, Step (one 10 ms step while paused), Restart (t = 0, keeping
the run or pause state), Speed × (sim seconds per wall second). Keyboard shortcuts are
not available: viser's browser client sends the server no key presses. Tab and Enter
reach every control.

**Replay**. The Replay tab's slider shows any moment of this session (its last hour) in the
scene, the status and the plots; Play at ×½ to ×10, one log row back or on, the previous or
next gesture, mode change or alarm. Meanwhile the live simulation is paused (the status says
REPLAY … live paused at …) unless "Keep the simulation running" is ticked; Back to live
returns. Open recording replays a run.mcap or run.csv of `auv-sim run` or of a download.

**Alarms**. The chips under the status are the active alarms (diver contact lost, too
close, too far, thruster saturation held for 1 s, numerical fault); each is also a toast
and a line in the event log when raised and cleared.

**Paper**. *Cooperation between Humans and Robots Underwater*: diver tracking with a
Kalman filter on USBL fixes (eqs. 5-8), moving path following around the diver
(eqs. 11-18), geometric attitude control on SO(3) (eqs. 21-26), the inner dynamic loop
(eq. 29) and the ocean-current observer; the simulation of Sec. VI is the `paper` preset.
The console starts with `console`, the same with the filter's R matched to the USBL noise
(the paper's fixed R loses the diver beyond about 1 m of noise).
"""


class HelpTab(Tab):
    title = "Help"
    icon = viser.Icon.HELP

    def __init__(self, context: TabContext) -> None:
        super().__init__(context)
        self.text = self.gui.add_markdown(HELP)
