"""The selectable trackers in the closed loop: the batch engine's routing, and the target of
issue 7 §2 over the console's whole USBL noise range."""

from __future__ import annotations

import numpy as np
import pytest
from parallel_runs import run_all

from console.tuning import USBL_SLIDERS
from sim.batch import batch_metrics, run_batch, scalar_only
from sim.config import preset, with_changes
from sim.runner import run

PAPER = preset("paper").params
SEEDS = 3
SIGMA_MAX = next(s.hi for s in USBL_SLIDERS if s.path == "sensors.sigma_xyz")  # 3 m


def test_the_batch_engine_runs_the_other_trackers_through_the_scalar_loop():
    """A mixed batch: the IMM and adaptive runs give exactly the runner's log; the CV run
    stays batched (with an R matched to the sensor too: tests/test_batch.py)."""
    changes = [{}, {"filter.kind": "imm"}, {"filter.kind": "adaptive"}]
    params = [with_changes(PAPER, {"duration": 6.0, **c}) for c in changes]
    assert [scalar_only(p) is None for p in params] == [True, False, False]
    runs = run_batch(params)
    for p, got in zip(params[1:], runs[1:], strict=True):
        np.testing.assert_array_equal(got.log.rows(), run(p).rows())
    assert np.isfinite(runs[1].log.column("manoeuvre_probability")).all()
    assert np.ptp(runs[2].log.column("r_sigma")) > 0.0  # the adaptive R moves
    assert np.array_equal(runs[0].log.column("r_sigma"), np.full(runs[0].log.n, 0.1**0.5))
    assert not runs[0].log.column("manoeuvre_probability").any()
    fractions = []
    assert batch_metrics(params, fractions.append)[1:] == [
        pytest.approx(r, nan_ok=True) for r in batch_metrics(params[1:])
    ]
    assert fractions[-1] == 1.0 and fractions == sorted(fractions)


def estimate_error(log, after: float = 0.0) -> np.ndarray:
    """The 3-D error of the diver estimate at each row from `after` s on, m."""
    err = log.columns("diver_hat_x", "diver_hat_y", "diver_hat_z") - log.columns(
        "diver_x", "diver_y", "diver_z"
    )
    return np.linalg.norm(err[log.column("t") >= after], axis=1)


def test_the_console_starts_with_r_matched_to_the_sensor():
    """A console started without --scenario runs the `console` preset: the paper scenario
    with the CV filter's R from the USBL model; the `paper` preset keeps the paper's R."""
    from console.app import parser

    assert parser().parse_args([]).scenario == "console"
    console = preset("console").params
    assert console == with_changes(PAPER, {"filter.match_sensor": True})
    assert (PAPER.filter.kind, PAPER.filter.match_sensor, PAPER.filter.r_diag) == (
        "cv", False, (0.1,) * 3)  # fmt: skip


@pytest.mark.slow
def test_the_trackers_keep_the_diver_over_the_whole_noise_range():
    """Seeds 0-2, 40 s, the console's default preset (R matched to the sensor; the adaptive
    tracker starts there) with each tracker at sigma 0.5, 1.5 and 3 m: no
    re-acquisition, never 5 s (the contact-lost alarm) without an accepted fix, and the
    estimate's RMS error after 10 s below the raw fixes' (sigma sqrt(3)). Measured at 3 m:
    CV 2.2 - 3.2 m, IMM 2.2 - 2.9 m, adaptive 2.4 - 3.2 m against 5.2 m (seed 0 the
    largest of seeds 0-4 for each)."""
    console = preset("console").params
    cases = [(kind, sigma) for sigma in (0.5, 1.5, SIGMA_MAX) for kind in ("cv", "imm", "adaptive")]
    params = [with_changes(console, {"seed": s, "duration": 40.0, "sensors.sigma_xyz": sigma,
                                     "filter.kind": kind})
              for kind, sigma in cases for s in range(SEEDS)]  # fmt: skip
    for i, log in enumerate(run_all(params)):  # match_sensor: scalar runs, on every core
        kind, sigma = cases[i // SEEDS]
        raw = sigma * np.sqrt(3.0)
        rms = float(np.sqrt(np.mean(estimate_error(log, 10.0) ** 2)))
        assert rms < raw, (kind, sigma, rms, raw)
        assert log.column("reacquisitions")[-1] == 0, (kind, sigma)
        assert log.column("fix_age").max() < console.guidance.alarm_contact_lost_s


def test_the_paper_filter_loses_the_diver_at_high_noise():
    """Why the console does not start with the paper's R = 0.1 m^2: at sigma = 2 m it gates
    the fixes, re-acquires again and again and its error exceeds the raw fixes'."""
    p = with_changes(PAPER, {"duration": 40.0, "sensors.sigma_xyz": 2.0})
    log = run(p)
    assert log.column("reacquisitions")[-1] >= 1
    assert log.column("fix_age").max() > p.guidance.alarm_contact_lost_s
    assert float(np.sqrt(np.mean(estimate_error(log, 10.0) ** 2))) > 2.0 * np.sqrt(3.0)


def test_the_tuning_tab_sets_the_tracker() -> None:
    """The Tuning tab's Diver tracker folder: kind, R source, R, sigma_q, gate and T_s reach
    the running sim, a bad choice is put back, and the IMM's mode probability is logged."""
    from console_testing import VirtualClock, offline_view

    clock = VirtualClock()
    with offline_view() as view:
        handles, tracker = view.panel.param_handles, view.panel.tuning.tracker
        handles["filter.kind"].value = "imm"
        tracker.r_source.value = "match the sensor"
        tracker.r_sigma.value = 1.5
        handles["filter.sigma_q"].value = 0.3
        handles["filter.gate_chi2"].value = 25.0
        handles["filter.sample_s"].value = 0.1
        clock.run(view, 2.0)
        f = view.session.params.filter
        assert (f.kind, f.match_sensor, f.sigma_q, f.gate_chi2, f.sample_s) == (
            "imm",
            True,
            0.3,
            25.0,
            0.1,
        )
        assert f.r_diag == pytest.approx((2.25,) * 3)
        tracker.r_source.value = "guess"
        clock.run(view, 0.2)
        assert tracker.r_source.value == "match the sensor"
        assert np.isfinite(view.session.log.column("manoeuvre_probability")[-1])


def test_the_plots_show_the_imm_and_adaptive_figures_only_with_their_tracker() -> None:
    """With the CV filter both plots say they do not apply; selecting the IMM draws its
    manoeuvre probability (from the selection on, a probability), selecting the adaptive
    tracker its R sigma estimate as logged, and hides the IMM's again."""
    from console_testing import VirtualClock, offline_view

    from console.plots import PLOTS, plotted
    from console.timeline import Timeline

    by_title = {spec.title: i for i, spec in enumerate(PLOTS)}
    imm, adaptive = (
        by_title["IMM manoeuvre probability [–]"],
        by_title["Adaptive R: σ estimate [m]"],
    )
    clock = VirtualClock()
    with offline_view("console") as view:
        plots, kind = view.plots, view.panel.param_handles["filter.kind"]
        clock.run(view, 3.0)
        for i, name in ((imm, "imm"), (adaptive, "adaptive")):
            assert not plots.handles[i].visible and plots.notes[i].visible
            assert f"only with the {name} tracker" in plots.notes[i].content
        kind.value = "imm"
        clock.run(view, 2.0)
        t, mu = plotted(plots.handles[imm])
        assert plots.handles[imm].visible and not plots.notes[imm].visible
        assert -2.2 < t[0] < -1.5 and len(t) > 10  # since the selection, not the CV stretch
        assert np.all((mu >= 0.0) & (mu <= 1.0)) and np.ptp(mu) > 0.0
        assert not plots.handles[adaptive].visible
        kind.value = "adaptive"
        clock.run(view, 2.0)
        t, r_hat = plotted(plots.handles[adaptive])
        assert plots.handles[adaptive].visible and not plots.handles[imm].visible
        log = view.session.log
        assert r_hat[-1] == pytest.approx(log.column("r_sigma")[log.n - 1])
        assert np.all(r_hat > 0.0) and plots.notes[imm].visible
        start = view.session.state.t + plotted(plots.handles[adaptive])[0][0]  # sim time
        view.timeline.request(lambda timeline: timeline.scrub(1.0))  # back in the CV stretch
        clock.run(view, 0.5)
        assert not plots.handles[adaptive].visible  # the CV filter ran then
        view.timeline.request(Timeline.back_to_live)
        clock.run(view, 0.5)
        again = view.session.state.t + plotted(plots.handles[adaptive])[0][0]
        assert again == pytest.approx(start)  # the live plot still starts at the selection


def test_the_r_inputs_show_the_sessions_r_after_a_preset_reset_and_a_scenario_load() -> None:
    """R σ and R source follow the session: a preset chosen in the Data tab puts back its R
    (and source), and so does a loaded scenario file."""
    from console_testing import VirtualClock, offline_view
    from viser import UploadedFile

    clock = VirtualClock()
    with offline_view("console") as view:
        tracker, data = view.panel.tuning.tracker, view.panel.data
        assert tracker.r_source.value == "match the sensor"
        tracker.r_source.value = "filter R"
        tracker.r_sigma.value = 1.5
        clock.run(view, 0.2)
        assert view.session.params.filter.r_diag == pytest.approx((2.25,) * 3)
        data.scenario_choice.value = "paper"
        clock.run(view, 0.2)
        assert view.session.params.filter == PAPER.filter
        assert (tracker.r_sigma.value, tracker.r_source.value) == (0.32, "filter R")
        text = b'preset = "paper"\n[filter]\nr_diag = [0.49, 0.49, 0.49]\nmatch_sensor = true\n'
        data._on_upload(UploadedFile("r.toml", text))
        clock.run(view, 0.2)
        assert view.session.params.filter.r_diag == (0.49,) * 3
        assert (tracker.r_sigma.value, tracker.r_source.value) == (0.7, "match the sensor")


def test_a_moved_diver_is_reacquired_logged_and_alarmed() -> None:
    """A drag of the diver by 20 m: the paper filter gates the fixes out, re-acquires it
    within a few fixes, logs the count and raises the re-acquired alarm."""
    from console.alarms import Alarm, active_conditions
    from sim import commands as cmd
    from sim.log import Log
    from sim.loop import init_state, step

    p = with_changes(PAPER, {"duration": 40.0})
    state, log, alarmed = init_state(p), Log.with_capacity(5000), set()
    for k in range(round(30.0 / p.dt)):
        command = cmd.MoveDiver((0.0, 20.0, 15.0)) if k == 1500 else None
        state, out = step(state, command, p)
        log.record(out)
        alarmed |= set(active_conditions(out, p, None))
    assert state.tracker.n_reacquired == 1 and 15.0 < state.tracker.t_reacquired < 20.0
    assert log.column("reacquisitions")[-1] == 1 and Alarm.REACQUIRED in alarmed
    assert np.linalg.norm(out.diver_p_hat - out.diver_p) < 1.0
