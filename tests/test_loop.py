"""The closed loop: determinism, modes and gestures, bumpless transitions, faults."""

import ast
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from parallel_runs import run_all

from sim import commands as cmd
from sim.config import ConfigError, preset, with_changes
from sim.log import INDEX, Log
from sim.loop import init_state, step
from sim.metrics import metrics
from sim.params import HeadingMode, PositionMode, SimParams
from sim.report import write_report
from sim.runner import run
from sim.sensors import FixEvent

PAPER = preset("paper").params


def test_same_seed_same_bits_other_seed_other_run():
    short = with_changes(PAPER, {"duration": 20.0})
    a, b = run(short).rows(), run(short).rows()
    assert np.array_equal(a, b)
    c = run(with_changes(short, {"seed": 1})).rows()
    assert not np.array_equal(a, c)


def test_sim_core_never_imports_the_ui():
    code = "import sim.cli, sim.runner, sim.report, sys; print('viser' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


UI_PACKAGES = {"console", "viser"}


def ui_imports(path: Path) -> list[str]:
    """Every import of a UI package in `path`, at any depth (in functions too), and every
    literal `importlib.import_module("console...")`/`__import__`, as "file:line module"."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            modules = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            modules = [node.module or ""] if node.level == 0 else []
        elif isinstance(node, ast.Call) and _is_import_call(node.func) and node.args:
            first = node.args[0]
            modules = [first.value] if isinstance(first, ast.Constant) else []
        else:
            continue
        found += [f"{path.name}:{node.lineno} {m}" for m in modules if _is_ui(m)]
    return found


def _is_import_call(func: ast.expr) -> bool:
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
    return name in ("import_module", "__import__")


def _is_ui(module: object) -> bool:
    return isinstance(module, str) and module.split(".")[0] in UI_PACKAGES


def test_no_sim_module_imports_the_ui_even_inside_a_function():
    sources = sorted((Path(__file__).parents[1] / "sim").glob("*.py"))
    assert len(sources) > 20
    assert [hit for path in sources for hit in ui_imports(path)] == []


def test_the_ui_import_scan_finds_lazy_and_dynamic_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import os\nfrom rich.console import Console\nfrom . import console\n"
        "def f():\n    from console.html_replay import write_html\n    import viser.infra\n"
        "    importlib.import_module('console.scene')\n"
    )
    assert ui_imports(probe) == [
        "probe.py:5 console.html_replay",
        "probe.py:6 viser.infra",
        "probe.py:7 console.scene",
    ]


class Loop:
    """A running loop that records what each step reports."""

    def __init__(self, params=PAPER, seed=0):
        self.params = with_changes(params, {"seed": seed}) if seed else params
        self.state = init_state(self.params)
        self.outputs = []

    def run_for(self, seconds, command=None):
        for k in range(round(seconds / self.params.dt)):
            self.state, out = step(self.state, command if k == 0 else None, self.params)
            self.outputs.append(out)
        return self.outputs[-1]


GESTURE_MODES = {  # in an order where each gesture changes the mode
    cmd.Gesture.STAY: ("position_mode", PositionMode.HOLD),
    cmd.Gesture.FOLLOW_ME: ("position_mode", PositionMode.FOLLOW),
    cmd.Gesture.GO_TO_SITE: ("position_mode", PositionMode.GO_TO),
    cmd.Gesture.LOOK_AT_ME: ("heading_mode", HeadingMode.FACE_DIVER),
    cmd.Gesture.POINT_TO_SITE: ("heading_mode", HeadingMode.FACE_SITE),
    cmd.Gesture.LEAD_THE_WAY: ("heading_mode", HeadingMode.ALONG_TRACK),
    cmd.Gesture.OK: ("heading_mode", HeadingMode.AUTO),
}


def test_every_gesture_reaches_its_mode_and_references_stay_continuous():
    """Mode changes are bumpless: at each switch the reference position, heading and
    velocity move no more than in an ordinary step (fixes, at whole seconds, are avoided:
    a fix moves the diver estimate and so p_d, by design of eq. (11))."""
    loop = Loop()
    loop.run_for(60.5)
    switches = []
    for gesture, (field, mode) in GESTURE_MODES.items():
        start = len(loop.outputs)
        switches.append(start)
        loop.run_for(15.0, cmd.DiverGesture(gesture))
        assert getattr(loop.outputs[start], field) is mode
        assert getattr(loop.outputs[start - 1], field) is not mode
    dt = PAPER.dt
    for k in switches:
        before, after = loop.outputs[k - 1], loop.outputs[k]
        assert np.linalg.norm(after.p_d - before.p_d) < 0.01
        assert np.linalg.norm(after.nu_d[:3] - before.nu_d[:3]) < 0.02
        assert abs(after.psi_ref - before.psi_ref) <= PAPER.guidance.heading_rate_max * dt + 1e-12
    psi_ref = np.array([o.psi_ref for o in loop.outputs])
    turns = np.abs((np.diff(psi_ref) + math.pi) % (2 * math.pi) - math.pi)
    assert np.max(turns) <= PAPER.guidance.heading_rate_max * dt + 1e-12


def test_go_to_site_arrives_and_holds_there_facing_the_diver_on_request():
    loop = Loop()
    loop.run_for(5.0, cmd.DiverGesture(cmd.Gesture.GO_TO_SITE))
    out = loop.run_for(150.0)
    assert np.linalg.norm(out.eta[:3] - PAPER.site) < 0.3
    out = loop.run_for(30.0, cmd.DiverGesture(cmd.Gesture.LOOK_AT_ME))
    bearing = math.atan2(*(out.diver_p_hat - out.eta[:3])[1::-1])
    assert abs((out.eta[5] - bearing + math.pi) % (2 * math.pi) - math.pi) < math.radians(5)


def test_stay_holds_the_position_where_it_was_commanded():
    loop = Loop()
    here = loop.run_for(60.0).eta[:3]
    loop.run_for(1.0, cmd.DiverGesture(cmd.Gesture.STAY))
    positions = np.array([o.eta[:3] for o in loop.outputs[-100:]])
    out = loop.run_for(60.0)
    assert np.linalg.norm(out.eta[:3] - here) < 0.5
    assert out.range > 4.0 + 2.0  # the diver swims away meanwhile
    assert np.all(np.linalg.norm(positions - here, axis=1) < 0.5)


def test_go_to_a_given_point():
    loop = Loop()
    goal = (20.0, 20.0, 25.0)
    out = loop.run_for(120.0, cmd.SetPositionMode(PositionMode.GO_TO, goal))
    assert np.linalg.norm(out.eta[:3] - np.array(goal)) < 0.3
    assert np.allclose(out.p_d_site, goal)


def test_moved_and_swimming_diver_is_found_again():
    loop = Loop()
    loop.run_for(60.0)
    loop.run_for(1.0, cmd.MoveDiver((0.0, 20.0, 15.0)))
    out = loop.run_for(90.0, cmd.SetDiverVelocity((0.0, -0.2, 0.0)))
    assert np.allclose(out.diver_v, (0.0, -0.2, 0.0))
    assert np.linalg.norm(out.diver_p_hat - out.diver_p) < 1.0
    assert abs(out.range - 4.0) < 1.0


def test_the_diver_never_leaves_its_depth_range():
    """Whatever the motion or a drag asks, the diver stays within [depth_min, depth_max]
    (seabed and surface): at a bound the vertical velocity stops."""
    for motion in ("constant", "scripted", "wander"):
        changes = {"diver.motion": motion, "diver.legs": ((5.0, (0.0, 0.0, 0.5)),)}
        loop = Loop(with_changes(PAPER, changes))
        loop.run_for(1.0, cmd.SetDiverVelocity((0.0, 0.0, 0.5)))
        out = loop.run_for(60.0)  # 0.5 m/s down from 20 m would be 50 m deep
        depths = np.array([o.diver_p[2] for o in loop.outputs])
        assert depths.max() <= PAPER.diver.depth_max, motion
        if motion != "wander":  # the wandering swimmer may turn back before the seabed
            assert depths.max() == PAPER.diver.depth_max and out.diver_v[2] == 0.0, motion
    out = loop.run_for(0.01, cmd.MoveDiver((0.0, 0.0, 500.0)))
    assert out.diver_p[2] == pytest.approx(PAPER.diver.depth_max)
    out = loop.run_for(0.01, cmd.MoveDiver((0.0, 0.0, -3.0)))
    assert out.diver_p[2] == pytest.approx(PAPER.diver.depth_min)


def test_a_numerical_fault_stops_the_loop_without_raising():
    loop = Loop()
    loop.run_for(1.0)
    bad = loop.state.x.copy()
    bad[7] = np.nan
    loop.state = loop.state._replace(x=bad)
    loop.run_for(0.05)
    assert loop.state.fault is not None and "numerical fault" in loop.state.fault
    frozen_t = loop.state.t
    loop.run_for(0.05)
    assert loop.state.t == frozen_t


def test_a_fix_older_than_the_estimate_is_dropped():
    loop = Loop()
    loop.run_for(10.5)
    stale = FixEvent(t_meas=9.5, t_arrival=loop.state.t, z_n=np.array([50.0, 50.0, 20.0]))
    before = loop.state.tracker
    loop.state = loop.state._replace(pending=(stale,))
    loop.run_for(0.01)
    assert loop.state.tracker is before and loop.state.pending == ()


def test_diver_parked_at_the_site_keeps_commands_within_limits():
    """The closest point to the site is undefined over it: gamma_dot_d is regularised and
    v_d limited, so the vehicle neither races round the circle nor saturates."""
    legs = ((100.0, (0.25, 0.05, 0.0)), (1.0, (0.0, 0.0, 0.0)))
    params = with_changes(PAPER, {"diver.motion": "scripted", "diver.legs": legs})
    loop = Loop(params)
    loop.run_for(220.0)
    v_d = np.array([o.nu_d[:3] for o in loop.outputs])
    assert np.all(np.abs(v_d) <= np.array(params.gains.speed_limits) + 1e-9)
    assert loop.state.saturated_steps / loop.state.k < 0.02
    ranges = np.array([o.range for o in loop.outputs[12000:]])
    assert np.all(np.abs(ranges - 4.0) < 1.2)


def test_realistic_usbl_delays_drops_and_blinds():
    params = with_changes(PAPER, {"sensors.usbl_model": "realistic", "sensors.dropout_prob": 0.3})
    loop = Loop(params)
    loop.run_for(100.0)
    tracker = loop.state.tracker
    assert tracker.n_missed > 10 and tracker.n_accepted > 40
    last = loop.state.last_event
    assert last.t_arrival - last.t_meas == pytest.approx(2 * 4.0 / 1500.0, rel=0.3)
    blind = with_changes(
        PAPER,
        {
            "sensors.usbl_model": "realistic",
            "sensors.blind_cone_deg": 89.0,
            "sensors.dropout_prob": 0.0,
            "initial.eta0": (5, 5, 40, 0, 0, 0),
        },
    )
    loop = Loop(blind)
    loop.run_for(5.0)  # the diver is straight above: every ping falls in the blind cone
    assert loop.state.tracker.n_accepted == 0 and loop.state.tracker.n_missed >= 4


@pytest.mark.slow  # five 200 s runs: about 10 s idle
def test_paper_scenario_reproduces_section_vi():
    """Paper, Section VI: range held at about 4 m with a maximum error of about 0.5 m after
    convergence, heading to the site. The paper preset's filter predicts every T_s = dt and
    updates at the 1 s fixes; our max errors over seeds 0-4: 0.33 - 0.46 m (one prediction
    per fix gives 0.53 - 0.87 m; README, "Paper figures")."""
    site = PAPER.site
    for log in run_all([with_changes(PAPER, {"seed": seed}) for seed in range(5)]):
        t, rng = log.column("t"), log.column("range")
        inside = np.abs(rng - 4.0) <= 0.25
        assert inside.any()
        converged = t[np.argmax(inside)]
        assert converged < 50.0  # 31 - 47 s
        after = np.abs(rng[t >= converged] - 4.0)
        assert after.max() < 0.5  # the paper's bound
        assert np.sqrt(np.mean(after**2)) < 0.3
        bearing = np.arctan2(site[1] - log.column("y"), site[0] - log.column("x"))
        heading_error = np.abs((log.column("psi") - bearing + np.pi) % (2 * np.pi) - np.pi)
        assert np.degrees(heading_error[t > 60].max()) < 5.0


def test_with_a_sharper_diver_fix_the_range_stays_within_the_papers_half_metre():
    """The controller meets the paper's 4 +- 0.5 m at all times once the diver estimate is
    good: the same scenario with the realistic USBL (about 0.1 m at 4 m) instead of the
    paper's 0.4 m i.i.d. fixes. Our figures: max 0.25 m, RMS 0.04 - 0.05 m."""
    base = preset("realistic_usbl").params
    params = [with_changes(base, {"seed": seed}) for seed in range(3)]
    for p, log in zip(params, run_all(params), strict=True):
        figures = metrics(log, p)
        assert figures["convergence_time_s"] < 45.0
        assert figures["range_max_abs_error_m"] < 0.5
        assert figures["range_rmse_m"] < 0.1


def test_live_parameter_changes_take_effect_from_the_next_step():
    """A running loop given new params (as the console does): the range settles at the new
    r_safe, the observer finds the new current, a new gain acts on the next step's v_d."""
    loop = Loop(with_changes(PAPER, {"dt": 0.02}))
    loop.run_for(40.0)
    changed = with_changes(loop.params, {"guidance.r_safe": 6.0, "current.v_n": [0.0, 0.3, 0.0]})
    before = step(loop.state, None, loop.params)[1]
    faster = step(loop.state, None, with_changes(loop.params, {"gains.k_p": 1.0}))[1]
    assert np.linalg.norm(faster.nu_d[:3] - before.nu_d[:3]) > 1e-3
    loop.params = changed
    loop.run_for(80.0)
    late = loop.outputs[-1000:]
    assert all(abs(o.range - 6.0) < 0.7 for o in late)
    assert np.allclose(late[-1].current, [0.0, 0.3, 0.0])
    assert np.linalg.norm(late[-1].current_hat - [0.0, 0.3, 0.0]) < 0.05


def on_ellipse_log() -> tuple[Log, SimParams]:
    """A log of an AUV exactly on the ellipse a = 6, b = 3 round a still diver."""
    ellipse = {"guidance.path_shape": "ellipse", "guidance.ellipse_axes": [6.0, 3.0]}
    params = with_changes(preset("paper").params, ellipse)
    log = Log.with_capacity(200)
    log.n = 200
    gamma = np.linspace(0.0, 2 * np.pi, log.n)
    diver = np.array([5.0, 5.0, 20.0])
    on_path = diver + np.stack([6.0 * np.cos(gamma), 3.0 * np.sin(gamma), 0 * gamma], axis=1)
    for name, values in {"t": gamma, "range": np.linalg.norm(on_path - diver, axis=1),
                         "x": on_path[:, 0], "y": on_path[:, 1], "psi": 0 * gamma,
                         "phi": 0 * gamma, "theta": 0 * gamma}.items():  # fmt: skip
        log.data[:, INDEX[name]] = values
    for axis, i in zip("xyz", range(3), strict=True):
        log.data[:, INDEX[f"p_d_{axis}"]] = on_path[:, i]
        log.data[:, INDEX[f"diver_{axis}"]] = diver[i]
    return log, params


def test_range_figures_on_an_ellipse_are_against_the_path_point():
    """An AUV exactly on the ellipse (a = 6, b = 3) has no range error, though its range swings
    from 3 to 6 m; the same log read as the circle of r_safe = 4 m has the 2 m swing."""
    log, params = on_ellipse_log()
    figures = metrics(log, params)
    assert figures["convergence_time_s"] == 0.0 and figures["range_max_abs_error_m"] < 1e-12
    circle = metrics(log, replace(params, guidance=replace(params.guidance, path_shape="circle")))
    assert circle["range_max_abs_error_m"] > 1.9


def test_the_report_draws_the_ellipse_range_not_r_safe(tmp_path, monkeypatch):
    log, params = on_ellipse_log()
    drawn = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: drawn.append(fig))
    write_report(log, params, "ellipse", tmp_path / "report.png")
    wanted = next(line for line in drawn[0].axes[0].lines if line.get_linestyle() == "--")
    assert wanted.get_label() == "the ellipse's range (|p_d - diver|)"
    assert np.allclose(wanted.get_ydata(), log.column("range"))  # swings 3-6 m, not 4 m


def test_an_ellipse_inside_the_too_close_range_is_refused():
    too_narrow = {"guidance.path_shape": "ellipse", "guidance.ellipse_axes": [6.0, 2.5]}
    with pytest.raises(ConfigError, match=r"ellipse_axes = \(6.0, 2.5\).*r_safe - alarm_close"):
        with_changes(preset("paper").params, too_narrow)
