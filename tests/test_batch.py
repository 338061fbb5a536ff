"""sim.batch gives, run by run, what the scalar loop gives (sim.runner.run + sim.metrics).

The scalar side replicates runner.run's loop (to read the final state's fix counts); one test
checks that replica against sim.runner.run itself. Tolerances: metrics 1e-9 relative,
positions 1e-9 m, every log column 1e-9 (relative above 1, absolute below).
"""

from __future__ import annotations

import math
import random
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

from sim.batch import BatchRun, batch_metrics, run_batch, scalar_only
from sim.config import preset, with_changes
from sim.log import COLUMNS, INDEX, Log
from sim.loop import init_state, step
from sim.metrics import METRIC_NAMES, metrics
from sim.params import GuidanceParams, HeadingMode, PathAnchor, PathShape, TargetFrame
from sim.runner import SimulationError, run

PAPER = preset("paper").params
POSITIONS = [INDEX[f"{w}{a}"] for w in ("", "diver_", "diver_hat_", "p_d_") for a in "xyz"]


def scalar_run(params) -> tuple[Log | None, str | None, int, int]:
    """runner.run's loop: (log, error text, n_accepted, n_rejected) of the final state."""
    n_steps = round(params.duration / params.dt)
    log = Log.with_capacity(n_steps // params.log_every + 1)
    state = init_state(params)
    for k in range(n_steps):
        state, outputs = step(state, None, params)
        if k % params.log_every == 0:
            log.record(outputs)
        if state.fault is not None:
            error = f"t = {outputs.t:.2f} s: {state.fault}"
            return None, error, state.tracker.n_accepted, state.tracker.n_rejected
    return log, None, state.tracker.n_accepted, state.tracker.n_rejected


def batch_and_scalar(params_list, workers: int = 2):
    """(run_batch, the scalar runs): the scalar runs in worker processes meanwhile."""
    with ProcessPoolExecutor(workers) as pool:
        scalar = [pool.submit(scalar_run, p) for p in params_list]
        return run_batch(params_list), [future.result() for future in scalar]


def assert_logs_close(batch: Log, scalar: Log, tol: float = 1e-9) -> None:
    a, b = batch.rows(), scalar.rows()
    assert a.shape == b.shape
    assert batch.data.shape == scalar.data.shape  # the same capacity as Log.with_capacity
    both_nan = np.isnan(a) & np.isnan(b)
    err = np.where(both_nan, 0.0, np.abs(a - b) / np.maximum(1.0, np.abs(b)))
    worst = int(np.argmax(err.max(axis=0)))
    assert err.max() <= tol, f"{COLUMNS[worst]}: {err[:, worst].max():.3g}"


def assert_same_run(got: BatchRun, want) -> None:
    log, error, n_accepted, n_rejected = want
    assert got.error == error
    assert (got.n_accepted, got.n_rejected) == (n_accepted, n_rejected)
    if log is not None:
        assert_logs_close(got.log, log)


def assert_metrics_close(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for name, value in want.items():
        same = math.isnan(value) and math.isnan(got[name])
        assert same or math.isclose(got[name], value, rel_tol=1e-9, abs_tol=1e-12), name


def test_scalar_replica_is_the_runner():
    p = replace(PAPER, duration=10.0, seed=3)
    np.testing.assert_array_equal(scalar_run(p)[0].rows(), run(p).rows())


# Of seeds 0-19 (200 s), those that reject 0, 3 and 6 of their ~200 fixes: both branches
# of the gate, from none to the most rejections among the 20.
LONG_RUN_SEEDS = (0, 12, 18)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_paper_200_s():
    """The acceptance test of the issue: metrics 1e-9 relative, positions 1e-9 m over 200 s,
    the same accepted/rejected fix counts."""
    params = [replace(PAPER, seed=seed) for seed in LONG_RUN_SEEDS]
    runs, scalar = batch_and_scalar(params)
    rejected = [run.n_rejected for run in runs]
    assert min(rejected) == 0 and max(rejected) >= 5, rejected
    for p, got, (log, error, n_accepted, n_rejected) in zip(params, runs, scalar, strict=True):
        assert error is None and got.error is None
        assert (got.n_accepted, got.n_rejected) == (n_accepted, n_rejected)
        position_error = np.abs(got.log.rows()[:, POSITIONS] - log.rows()[:, POSITIONS])
        assert position_error.max() <= 1e-9
        assert_metrics_close(metrics(got.log, p), metrics(log, p))


@pytest.mark.slow
def test_other_presets():
    """Every other preset (40 s, two seeds each, in one batch): whole logs to 1e-9."""
    names = ("realistic_usbl", "wandering_diver", "survey_legs", "strong_current")
    params = [replace(preset(n).params, duration=40.0, seed=s) for n in names for s in (1, 2)]
    for got, want in zip(*batch_and_scalar(params), strict=True):
        assert_same_run(got, want)


def mixed_params():
    """Runs that differ in gains, r_safe, current, sensors, filter timing, diver motion,
    modes, path shape, target frame, anchor, dt, duration and log_every."""
    changes = [
        {"gains.k_p": 0.5, "gains.use_accel_feedforward": True, "log_every": 7},
        {"guidance.r_safe": 6.0, "guidance.heading_mode": "face_diver", "dt": 0.02},
        {"current.v_n": [0.0, 0.3, 0.0], "current.varying": True, "duration": 12.0},
        {"sensors.usbl_model": "realistic", "sensors.period_s": 0.7, "sensors.dvl_sigma": 0.02,
         "filter.sample_s": 0.3},
        {"diver.motion": "wander", "dt": 0.005, "duration": 8.0, "log_every": 1},
        {"diver.motion": "scripted",  # a sprint at 8 s: the tracker re-acquires it
         "diver.legs": [[3.0, [0.2, 0.0, 0.0]], [5, [0, 0.2, 0.1]], [7, [1.0, -0.5, 0.1]]]},
        {"guidance.position_mode": "hold", "guidance.heading_mode": "along_track"},
        {"guidance.position_mode": "go_to", "guidance.heading_mode": "face_site", "seed": 5},
        {"filter.gate_chi2": 2.0, "filter.sigma_q": 0.5, "sensors.sigma_xyz": 1.0,
         "filter.predict_per_fix": True},
        {"model_error": 0.3, "vehicle.mass": 14.0, "gains.kd_bandwidth": 8.0, "seed": 9},
        {"guidance.path_shape": "ellipse", "guidance.target_frame": "diver",
         "guidance.heading_mode": "velocity_then_site"},
        {"guidance.target_frame": "diver", "guidance.path_anchor": "fixed",
         "guidance.anchor_deg": -60.0, "diver.v0_n": [-0.2, 0.05, 0.0]},
    ]  # fmt: skip
    base = replace(PAPER, duration=15.0)
    return [with_changes(base, c) for c in changes]


def test_mixed_batch_equals_each_run_alone():
    for got, want in zip(*batch_and_scalar(mixed_params()), strict=True):
        assert_same_run(got, want)


def test_an_r_matched_to_the_sensor_equals_each_run_alone():
    """filter.match_sensor (the console's default): each fix's R is the USBL model's, the
    paper's sigma^2 I or the realistic model's along and across the line of sight (the
    diver estimate in the logs, to 1e-9, depends on every fix's R)."""
    console = preset("console").params
    realistic = with_changes(preset("realistic_usbl").params, {"filter.match_sensor": True})
    params = [
        replace(console, duration=40.0, seed=1),
        with_changes(console, {"duration": 40.0, "seed": 2, "sensors.sigma_xyz": 2.0}),
        replace(realistic, duration=40.0),
        with_changes(realistic, {"duration": 40.0, "seed": 3, "sensors.sigma_angle_deg": 3.0}),
    ]
    assert all(scalar_only(p) is None for p in params)
    runs, scalar = batch_and_scalar(params)
    for got, want in zip(runs, scalar, strict=True):
        assert_same_run(got, want)


def faulting(p):
    """A run that trips sim.loop.fault_of: the observer gain makes its Euler step unstable."""
    return replace(p, gains=replace(p.gains, observer_l1=300.0))


def test_a_faulted_run_reports_its_error_and_spares_the_others():
    good = replace(PAPER, duration=5.0)
    too_damped = replace(good, dt=0.05, vehicle=replace(good.vehicle, d_quad=(1e4,) * 6))
    params = [good, faulting(good), replace(good, seed=1), too_damped]
    runs = run_batch(params)
    for p, got in zip(params[1::2], runs[1::2], strict=True):
        with pytest.raises(SimulationError) as raised:
            run(p)
        assert got.log is None and got.error == str(raised.value)
    for got, want in zip(runs[::2], run_batch(params[::2]), strict=True):
        assert got.error is None
        np.testing.assert_array_equal(got.log.rows(), want.log.rows())
    assert_same_run(runs[2], scalar_run(params[2]))
    assert batch_metrics(params[:2])[1] == runs[1].error


def test_batch_of_one_equals_batch_of_many():
    """A run does not depend on its batch mates or its place among them (to BLAS rounding:
    the allocation's products round differently with the batch size, about 1e-14)."""
    params = [replace(p, duration=min(p.duration, 6.0)) for p in mixed_params()]
    params += [replace(PAPER, duration=6.0, seed=s) for s in range(6)]
    random.Random(0).shuffle(params)
    together = run_batch(params)
    for i in range(0, len(params), 3):
        (alone,) = run_batch([params[i]])
        got = together[i]
        assert_logs_close(got.log, alone.log, tol=1e-12)
        assert (got.n_accepted, got.n_rejected) == (alone.n_accepted, alone.n_rejected)


def test_batch_metrics_are_the_metrics_of_the_logs():
    params = [replace(PAPER, duration=20.0, seed=s) for s in range(3)]
    for p, figures, got in zip(params, batch_metrics(params), run_batch(params), strict=True):
        assert_metrics_close(figures, metrics(got.log, p))
        assert tuple(figures) == METRIC_NAMES  # the names sweeps and tunes write


def test_empty_batch():
    assert run_batch([]) == [] and batch_metrics([]) == []


def test_the_progress_hook_reports_the_fraction_of_steps_and_can_stop_the_batch():
    params = [with_changes(PAPER, {"duration": d, "seed": i}) for i, d in enumerate((3.0, 5.0))]
    seen: list[float] = []
    hooked = batch_metrics(params, progress=seen.append)
    assert repr(hooked) == repr(batch_metrics(params))  # repr: nan == nan
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen)
    assert 100 <= len(seen) <= 500 / 5 + 2  # every 5 steps of 500 (1 %), and at the end
    assert max(np.diff(seen)) <= 0.011

    class StopError(Exception):
        pass

    def stop(fraction: float) -> None:
        if fraction > 0.5:
            raise StopError

    with pytest.raises(StopError):
        run_batch(params, progress=stop)


def test_plain_strings_for_modes_run_as_their_enums():
    """Code that builds params with plain strings (no validation) gets the same run as with
    the enums, in the scalar loop and the batch (they once read "diver" and "ellipse" apart)."""
    enums = {"path_shape": PathShape.ELLIPSE, "target_frame": TargetFrame.DIVER,
             "path_anchor": PathAnchor.FIXED, "heading_mode": HeadingMode.FACE_DIVER}  # fmt: skip
    with_enums = replace(PAPER, duration=4.0, guidance=replace(PAPER.guidance, **enums))
    strings = {**vars(with_enums.guidance), **{name: str(v) for name, v in enums.items()}}
    with_strings = replace(with_enums, guidance=GuidanceParams(**strings))
    want = scalar_run(with_enums)
    assert_same_run(run_batch([with_strings])[0], want)
    np.testing.assert_array_equal(scalar_run(with_strings)[0].rows(), want[0].rows())
