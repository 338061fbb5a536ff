"""`auv-sim sweep`: sweep files, expansion, common seeds, the executor, outputs, Ctrl-C."""

import csv
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.cli import main
from sim.config import preset, to_dict, validate
from sim.sweep import (
    ConsoleProgress,
    SweepError,
    chunk_size,
    evaluate,
    evaluate_chunk,
    load_sweep,
    metric_names,
)
from sim.sweep_report import summary_statistics

ROOT = Path(__file__).absolute().parents[1]


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.slow  # about 5 s alone, 13 s on a loaded machine
def test_monte_carlo_gives_the_numbers_of_auv_sim_run(tmp_path, capsys):
    """Seeds 3..5 of the paper preset: each runs.csv row equals metrics.json of `auv-sim run
    --seed S` (2 chunks on 2 worker processes)."""
    out = tmp_path / "mc"
    args = ["sweep", "--scenario", "paper", "--runs", "3", "--seed0", "3", "--duration", "40"]
    assert main([*args, "--workers", "2", "--chunk", "2", "--out", str(out)]) == 0
    rows = _rows(out / "runs.csv")
    assert [(r["run"], r["config"], r["seed"]) for r in rows] == [
        ("0", "0", "3"),
        ("1", "0", "4"),
        ("2", "0", "5"),
    ]
    assert list(rows[0])[3:-1] == list(metric_names()) and list(rows[0])[-1] == "error"
    for row in rows:
        single = tmp_path / f"run{row['seed']}"
        argv = ["run", "--duration", "40", "--seed", row["seed"], "--no-report", "--out"]
        assert main([*argv, str(single)]) == 0
        expected = json.loads((single / "metrics.json").read_text())
        assert row["error"] == ""
        for name in metric_names():
            want = expected[name]
            got = float(row[name])
            if want is None:
                assert math.isnan(got), name
            else:
                assert got == pytest.approx(want, rel=1e-9, abs=1e-12), name
    summary = _rows(out / "summary.csv")
    assert len(summary) == 1 and summary[0]["runs"] == "3" and summary[0]["errors"] == "0"
    assert (out / "sweep.png").stat().st_size > 10_000
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["status"] == "complete" and meta["executor"]["chunks"] == 2


GRID = """
name = "grid"
scenario = "paper"
seeds = 3
seed0 = 7
[overrides]
duration = 5
[grid]
gains.k_p = [0.2, 0.3]
"current.v_n[1]" = {linspace = [0.0, 0.2, 3]}
"""


def test_a_grid_expands_with_seeds_common_to_every_configuration(tmp_path):
    sweep = load_sweep(_write(tmp_path, GRID))
    assert len(sweep.configs) == 6 and sweep.seeds == (7, 8, 9)
    assert sweep.columns == ("gains.k_p", "current.v_n[1]")
    assert [c.values["current.v_n[1]"] for c in sweep.configs[:3]] == [0.0, 0.1, 0.2]
    assert sweep.configs[4].params.gains.k_p == 0.3
    assert sweep.configs[4].params.current.v_n == (0.15, 0.1, 0.0)
    runs = sweep.runs()
    assert [(r.config, r.seed) for r in runs[:7]] == [(c, 7) for c in range(6)] + [(0, 8)]
    assert sorted(r.run for r in runs) == list(range(18))
    for r in runs:  # each run is the configuration's params with the scenario seed s
        data = to_dict(sweep.configs[r.config].params)
        assert r.params == validate({**data, "seed": r.seed}) and r.run == r.config * 3 + (
            r.seed - 7
        )


def test_random_draws_are_reproducible_and_inside_their_box(tmp_path):
    text = """
seeds = 2
[random]
samples = 50
seed = 4
current.v_n = { uniform = [[0.0, -0.4, 0.0], [0.4, 0.4, 0.0]] }
sensors.sigma_xyz = { uniform = [0.1, 1.0] }
gains.k_p = { log_uniform = [0.1, 1.0] }
sensors.usbl_model = { choice = ["paper", "realistic"] }
"""
    a = load_sweep(_write(tmp_path, text))
    b = load_sweep(_write(tmp_path, text, "again.toml"))
    assert [c.values for c in a.configs] == [c.values for c in b.configs]
    other = load_sweep(_write(tmp_path, text.replace("seed = 4", "seed = 5"), "o.toml"))
    assert [c.values for c in other.configs] != [c.values for c in a.configs]
    v = [c.params.current.v_n for c in a.configs]
    assert all(0 <= x <= 0.4 and -0.4 <= y <= 0.4 and z == 0 for x, y, z in v)
    assert all(0.1 <= c.params.sensors.sigma_xyz <= 1.0 for c in a.configs)
    assert {c.params.sensors.usbl_model for c in a.configs} == {"paper", "realistic"}
    assert a.columns[:3] == ("current.v_n[0]", "current.v_n[1]", "current.v_n[2]")


def test_yaml_and_json_sweep_files_read_the_same(tmp_path):
    yaml_text = "seeds: 2\noverrides: {duration: 5}\ngrid:\n  gains.k_p: [0.2, 0.3]\n"
    json_text = '{"seeds": 2, "overrides": {"duration": 5}, "grid": {"gains": {"k_p": [0.2, 0.3]}}}'
    a = load_sweep(_write(tmp_path, yaml_text, "s.yaml"))
    b = load_sweep(_write(tmp_path, json_text, "s.json"))
    assert [c.params for c in a.configs] == [c.params for c in b.configs]


@pytest.mark.parametrize(
    "text,expected",
    [
        ("seeds = 0\n", "seeds = 0: Input should be greater than or equal to 1"),
        ('colour = "red"\n', "colour = 'red': unknown field; allowed: name, description"),
        ("[grid]\ngains.k_p = [0.2, 99]\n", "grid: gains.k_p = 99: Input should be less than or"),
        ("[grid]\ngains.k_pp = [1]\n", "grid.gains.k_pp: no field 'k_pp' in gains; allowed:"),
        ("[grid]\nseed = [1, 2]\n", "grid.seed: the seeds come from `seeds` and `seed0`"),
        (
            "[random]\nsamples = 5\nsensors.sigma_xyz = {uniform = [0.1, 12]}\n",
            "random (the high bound): sensors.sigma_xyz = 12.0: Input should be less than or",
        ),
        (
            "[random]\nsamples = 5\ncurrent.v_n = {normal = [0, 1]}\n",
            "random.current.v_n = {'normal': [0, 1]}: a random axis is {uniform",
        ),
        (
            '[grid]\n"current.v_n[1]" = [0.1, 4]\n',
            "grid: current.v_n.1 = 4: Input should be less than or equal to 3",
        ),
        (
            "[grid]\ndiver.depth_max = [10, 30]\n",
            "the diver's start depth p0_n[2] = 20.0 m is outside depth_min..depth_max",
        ),
        ('scenario = "nope.toml"\n', "no preset or file named"),
        ("[overrides]\ngains.k_p = -1\n", "overrides: gains.k_p = -1: Input should be greater"),
        ('[report]\nmetric = "speed"\n', "report.metric = 'speed': allowed are duration_s"),
    ],
)
def test_bad_sweep_files_name_the_field_value_and_rule(tmp_path, capsys, text, expected):
    path = _write(tmp_path, text)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err
    assert not (tmp_path / "out" / "runs.csv").exists()  # nothing started


def test_every_expanded_configuration_is_validated(tmp_path):
    # each value alone is valid, but a start at 35 m with depth_max 30 m is not
    text = "[grid]\ndiver.p0_n = [[5, 5, 20], [5, 5, 35]]\ndiver.depth_max = [40, 30]\n"
    with pytest.raises(SweepError) as error:
        load_sweep(_write(tmp_path, text))
    (problem,) = error.value.problems
    assert problem.startswith("configuration 3 (diver.p0_n=[5, 5, 35], diver.depth_max=30): ")
    assert "p0_n[2] = 35" in problem


def test_a_faulted_run_is_a_row_with_its_error_and_vector_axes_one_column_each(tmp_path):
    good = [13.7, 0.0, 33.0, 0.0, 0.8, 0.0]
    text = f"seeds = 2\n[overrides]\ndt = 0.05\nduration = 3\n[grid]\nvehicle.d_lin = [{good}, "
    text += "[1e4, 1e4, 1e4, 1e4, 1e4, 1e4]]\n"
    out = tmp_path / "out"
    assert main(["sweep", str(_write(tmp_path, text)), "--workers", "1", "--out", str(out)]) == 0
    rows = _rows(out / "runs.csv")
    assert [r["vehicle.d_lin[2]"] for r in rows] == ["33.0", "33.0", "10000.0", "10000.0"]
    assert [r["error"] == "" for r in rows] == [True, True, False, False]
    assert "numerical fault" in rows[2]["error"] and rows[2]["range_rmse_m"] == ""
    summary = _rows(out / "summary.csv")
    assert [s["errors"] for s in summary] == ["0", "2"]
    assert summary[1]["within_0.5m_fraction"] == "0"


def test_evaluate_returns_results_in_order_as_evaluate_chunk_does():
    base = to_dict(preset("paper").params)
    params = [validate({**base, "duration": 2.0, "seed": s}) for s in (5, 1, 3)]
    bad = validate({**base, "duration": 2.0, "dt": 0.05, "vehicle": {"d_quad": [1e4] * 6}})
    seen = []
    results = evaluate([*params, bad], workers=2, chunk=1, progress=lambda d, n: seen.append(d))
    alone = [evaluate_chunk([p])[0] for p in params]  # chunks of 1: batches of 1
    assert json.dumps(results[:3]) == json.dumps(alone)  # json: nan == nan
    assert isinstance(results[3], str) and "numerical fault" in results[3]
    assert seen[0] == 0 and seen[-1] == 4 and seen == sorted(seen)


def test_summary_statistics_percentiles_worst_and_the_fraction_within_half_a_metre():
    def run(error, converged=10.0, mean=4.1):
        return {
            "r_safe_m": 4.0,
            "convergence_time_s": converged,
            "range_mean_m": mean,
            "range_max_abs_error_m": error,
        }

    results = [run(0.1 * k, mean=4.0 + 0.01 * k) for k in range(1, 11)]  # 0.1 .. 1.0 m
    results += [run(math.nan, converged=math.nan, mean=math.nan), "t = 1 s: numerical fault"]
    stats = summary_statistics(results)
    assert stats["runs"] == 12 and stats["errors"] == 1
    assert stats["within_0.5m_fraction"] == pytest.approx(5 / 12)
    assert stats["converged_fraction"] == pytest.approx(10 / 12)
    # the run that never converged counts as +inf (the worst); the faulted one is left out
    assert stats["range_max_abs_error_m_median"] == pytest.approx(0.6)
    assert stats["range_max_abs_error_m_p5"] == pytest.approx(0.15)
    assert stats["range_max_abs_error_m_p95"] == math.inf  # 1 of 11 (> 5 %) never converged
    assert stats["range_max_abs_error_m_worst"] == math.inf
    assert stats["convergence_time_s_worst"] == math.inf
    assert stats["convergence_time_s_median"] == 10.0
    assert stats["range_mean_m_worst"] == math.inf
    converged = summary_statistics(results[:10])
    assert converged["range_max_abs_error_m_p95"] == pytest.approx(0.955)
    assert converged["range_mean_m_worst"] == pytest.approx(4.1)
    assert math.isnan(summary_statistics([])["within_0.5m_fraction"])


def _run(error: float, converged: float = 10.0) -> dict[str, float]:
    return {"r_safe_m": 4.0, "convergence_time_s": converged, "range_max_abs_error_m": error,
            "range_mean_m": 4.0 + error}  # fmt: skip


def test_configurations_that_do_not_converge_rank_below_and_are_marked_in_the_figure(
    tmp_path, capsys
):
    from sim import sweep_report

    sweep = load_sweep(_write(tmp_path, GRID.replace('"current.v_n[1]" = {linspace = '
                                                     "[0.0, 0.2, 3]}", "")))  # fmt: skip
    steady = [_run(0.6 + 0.01 * k) for k in range(10)]
    lucky = [_run(0.1)] * 8 + [_run(math.nan, math.nan)] * 2  # 2 of 10 never converged
    results = {0: lucky, 1: steady}
    assert sweep_report.summary_statistics(lucky)["range_max_abs_error_m_p95"] == math.inf
    sweep_report.print_table(sweep, results, limit=1)
    table = capsys.readouterr().out
    assert "the 1 best of 2 configurations" in table
    assert table.strip().splitlines()[-1].split()[0] == "1"  # the one that always converged
    sweep_report.write_summary(tmp_path / "summary.csv", sweep, results)
    row = _rows(tmp_path / "summary.csv")[0]
    assert row["range_max_abs_error_m_p95"] == "inf" and row["converged_fraction"] == "0.8"
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3)
    sweep_report._box(axes[0], sweep, results)
    sweep_report._scan(axes[1], sweep, results)
    sweep_report._scatter_panel(sweep.axes[0], None)(axes[2], sweep, results)
    assert [t.get_text() for t in axes[0].texts if "×" in t.get_text()] == ["×2"]
    assert [t.get_text() for t in axes[1].texts if t.get_text().startswith("×")] == ["×2"]
    assert [t.get_text() for t in axes[0].get_xticklabels()] == ["0\n0.2", "1\n0.3"]
    assert "faulted or never converged (2)" in axes[2].get_legend_handles_labels()[1]
    plt.close(fig)
    sweep_report.write_figure(tmp_path / "sweep.png", sweep, results)
    assert (tmp_path / "sweep.png").stat().st_size > 10_000


def test_chunks_are_large_batches_split_evenly_over_the_workers():
    base = to_dict(preset("paper").params)

    def runs(n, duration):
        return [validate({**base, "duration": duration})] * n

    assert chunk_size(runs(1000, 200.0), 2) == 500  # 2 chunks, one per worker
    assert chunk_size(runs(1000, 200.0), 16) == 63  # 16 chunks
    assert chunk_size(runs(20, 200.0), 2) == 10
    assert chunk_size(runs(5000, 200.0), 2) == 500  # MAX_CHUNK 512: 10 chunks of 500
    assert chunk_size(runs(1000, 3600.0), 2) == 56  # memory: at most 59 one-hour runs
    assert chunk_size(runs(6, 4.0), 2) == 6  # 0.3 s of work in all: one chunk


def test_progress_without_a_terminal_prints_plain_lines():
    stream = io.StringIO()
    with ConsoleProgress("sweep t", stream=stream, every_s=3600) as progress:
        for done in (0, 5, 10):
            progress(done, 10)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2  # the first and the last; the middle one is within every_s
    assert lines[-1].startswith("sweep t: 10/10 runs (100 %)") and "runs/s, ETA 0 s" in lines[-1]


def test_progress_moves_during_a_chunk_on_local_workers(monkeypatch):
    """One chunk of 4 runs on one worker: the progress rises during it, from the steps."""
    import sim.sweep

    monkeypatch.setattr(sim.sweep, "POLL_S", 0.05)
    params = [validate({**to_dict(preset("paper").params), "duration": 15.0, "seed": s})
              for s in range(4)]  # fmt: skip
    seen: list[float] = []
    evaluate(params, workers=1, chunk=4, progress=lambda d, n: seen.append(d))
    assert seen[0] == 0 and seen[-1] == 4 and seen == sorted(seen)
    assert any(0 < d < 4 for d in seen), seen
    stream = io.StringIO()
    progress = ConsoleProgress("sweep", stream=stream, every_s=0.0)
    with progress:
        progress(0, 200)
        progress(37.6, 200)
    assert "sweep: 37/200 runs (19 %)" in stream.getvalue()


def test_the_example_sweep_files_are_valid():
    for name in ("sweep_kp_lambda.toml", "sweep_current_usbl.toml"):
        sweep = load_sweep(ROOT / "examples" / name)
        assert len(sweep.configs) in (9, 200)


@pytest.mark.slow  # about 5 s alone, 10 s on a loaded machine
def test_ctrl_c_keeps_the_finished_runs_and_writes_their_summary(tmp_path):
    """SIGINT to the whole process group, as a terminal sends it: exit 130, the finished rows
    kept (runs.csv sorted), summary and png written, every worker process gone."""
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "sim.cli", "sweep", "--scenario", "paper", "--runs", "200",
            "--duration", "3", "--workers", "2", "--chunk", "2", "--out", str(out)]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def default_sigint() -> None:  # even if pytest ignores it (started with `&` by a script)
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen(argv, cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint)  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            rows = (out / "runs.csv").read_text().count("\n") if (out / "runs.csv").exists() else 0
            if rows >= 5 or proc.poll() is not None:
                break
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "stopped; keeping the" in err and "Traceback" not in err
    rows = _rows(out / "runs.csv")
    assert 4 <= len(rows) < 200
    assert [int(r["run"]) for r in rows] == sorted(int(r["run"]) for r in rows)
    summary = _rows(out / "summary.csv")
    assert summary[0]["runs"] == str(len(rows))
    assert (out / "sweep.png").exists()
    assert json.loads((out / "sweep.json").read_text())["status"] == "interrupted"
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # the workers and the forkserver have exited too
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("processes of the sweep are still running after it exited")


def test_the_readme_sweep_file_is_valid(tmp_path):
    section = (ROOT / "README.md").read_text().split("## Monte Carlo and sweeps")[1]
    text = section.split("```toml\n")[1].split("```")[0]
    sweep = load_sweep(_write(tmp_path, text))
    assert len(sweep.configs) == 9 * 50 and len(sweep.seeds) == 20
    assert sweep.columns[:2] == ("gains.k_p", "gains.lambda_p")


def test_resume_runs_only_what_is_missing_and_refuses_another_sweep(tmp_path, capsys):
    path = _write(tmp_path, GRID.replace("seeds = 3", "seeds = 2"))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--workers", "2", "--out", str(out)]) == 0
    complete = (out / "runs.csv").read_text()
    lines = complete.splitlines(keepends=True)
    cut = [*lines[:4], lines[4][:30]]  # 3 runs kept, a 4th cut short by a crash
    (out / "runs.csv").write_text("".join(cut))
    capsys.readouterr()
    assert main(["sweep", str(path), "--workers", "2", "--resume", "--out", str(out)]) == 0
    assert "resuming: 3 run(s) already in" in capsys.readouterr().out
    assert (out / "runs.csv").read_text() == complete
    other = _write(tmp_path, path.read_text().replace("0.3]", "0.35]"), "other.toml")
    assert main(["sweep", str(other), "--resume", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "its runs are of another sweep" in err and "axes: " in err


def test_resume_keeps_faulted_runs_and_an_unreadable_runs_csv_is_a_clear_error(tmp_path, capsys):
    text = "seeds = 2\n[overrides]\ndt = 0.05\nduration = 3\n[grid]\nvehicle.d_lin = "
    text += "[[13.7, 0.0, 33.0, 0.0, 0.8, 0.0], [1e4, 1e4, 1e4, 1e4, 1e4, 1e4]]\n"
    path, out = _write(tmp_path, text), tmp_path / "out"
    argv = ["sweep", str(path), "--workers", "1", "--out", str(out)]
    assert main(argv) == 0
    complete = (out / "runs.csv").read_text()
    assert main([*argv, "--resume"]) == 0
    assert "resuming: 4 run(s) already in" in capsys.readouterr().out
    assert (out / "runs.csv").read_text() == complete
    assert "numerical fault" in _rows(out / "runs.csv")[2]["error"]
    (out / "runs.csv").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe binary\n")
    assert main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "is not a runs.csv" in err and "Traceback" not in err


def test_resume_refuses_another_duration_scenario_or_overrides_saying_what_differs(
    tmp_path, capsys
):
    path = _write(tmp_path, GRID.replace("seeds = 3", "seeds = 1"))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--workers", "1", "--no-plot", "--out", str(out)]) == 0
    complete = (out / "runs.csv").read_text()
    capsys.readouterr()
    cases = [
        (path, ["--duration", "4"], "duration: 5.0 there, 4.0 now"),
        (_write(tmp_path, path.read_text().replace('"paper"', '"strong_current"'), "b.toml"),
         [], 'scenario: "paper" there, "strong_current" now'),
        (_write(tmp_path, path.read_text() + "", "c.toml"), ["--runs", "2"], "seeds: "),
        (_write(tmp_path, path.read_text().replace("duration = 5", "duration = 5\nmodel_error "
                                                   "= 0.2"), "d.toml"),
         [], "model_error: 0.1 there, 0.2 now"),
    ]  # fmt: skip
    for file, extra, says in cases:
        argv = ["sweep", str(file), *extra, "--workers", "1", "--resume", "--out", str(out)]
        assert main(argv) == 2, says
        err = capsys.readouterr().err
        assert "its runs are of another sweep" in err and says in err, err
        assert (out / "runs.csv").read_text() == complete
    (out / "sweep.json").unlink()
    assert main(["sweep", str(path), "--workers", "1", "--resume", "--out", str(out)]) == 2
    assert "sweep.json is missing" in capsys.readouterr().err


@pytest.mark.parametrize(
    "address, says",
    [
        ("notanaddress", "no port"),
        ("10.0.0.5", "no port"),
        ("tcp://10.0.0.5", "no port"),
        ("10.0.0.5:port", "is not a number"),
        ("udp://10.0.0.5:8786", "scheme udp:// is not supported"),
        ("tcp://bad host:8786", "is not a host name"),
    ],
)
@pytest.mark.parametrize("command", ["sweep", "tune"])
def test_a_malformed_cluster_address_is_a_fast_clear_error(tmp_path, capsys, command, address,
                                                           says):  # fmt: skip
    out = tmp_path / "out"
    what = ["--scenario", "paper", "--duration", "1"]
    what += ["--runs", "1"] if command == "sweep" else ["--gains", "k_p", "--trials", "1"]
    start = time.monotonic()
    assert main([command, *what, "--cluster", address, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert says in err and "tcp://HOST:PORT" in err and "Traceback" not in err
    assert time.monotonic() - start < 5 and not out.exists()


def test_well_formed_cluster_addresses_pass_the_check():
    from sim.sweep import address_problem

    for address in ("tcp://10.0.0.5:8786", "10.0.0.5:8786", "tls://sched.lan:8786",
                    "tcp://[::1]:8786", "localhost:8786"):  # fmt: skip
        assert address_problem(address) is None, address


def test_a_new_sweep_removes_its_own_earlier_outputs_and_nothing_else(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("runs.csv", "sweep.png", "sweep.json", "notes.txt"):
        (out / name).write_text("old\n")
    argv = ["sweep", "--scenario", "paper", "--runs", "1", "--duration", "1", "--workers", "1"]
    assert main([*argv, "--no-plot", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert (
        f"removed the outputs of an earlier run in {out}: runs.csv, sweep.png, sweep.json" in said
    )
    assert not (out / "sweep.png").exists() and (out / "notes.txt").read_text() == "old\n"
    assert len(_rows(out / "runs.csv")) == 1 and (out / "summary.csv").is_file()
    assert main([*argv, "--no-plot", "--resume", "--out", str(out)]) == 0
    assert "removed" not in capsys.readouterr().out


def test_a_batch_that_raises_is_split_down_to_the_run_that_raises(monkeypatch):
    import sim.sweep

    base = to_dict(preset("paper").params)
    params = [validate({**base, "duration": 0.5, "seed": s}) for s in range(5)]
    real = sim.sweep.batch_metrics

    def flaky(batch):
        if any(p.seed == 3 for p in batch):
            raise ValueError("a bug in the engine")
        return real(batch)

    monkeypatch.setattr(sim.sweep, "batch_metrics", flaky)
    results = evaluate_chunk(params)
    assert results[3] == "ValueError: a bug in the engine"
    assert [isinstance(r, dict) for r in results] == [True, True, True, False, True]


@pytest.mark.slow  # about 4 s alone, 8 s on a loaded machine
def test_a_local_worker_that_dies_loses_no_run():
    """SIGKILL to a worker process of the pool once the first chunk is back: the pool is
    rebuilt, the chunks not delivered run again, and every result is the undisturbed one."""
    import psutil

    base = to_dict(preset("paper").params)
    params = [validate({**base, "duration": 2.0, "seed": s}) for s in range(8)]
    killed = []

    def kill_a_worker(done: int, total: int) -> None:
        if done and not killed:
            forkserver_children = [
                p for c in psutil.Process().children() for p in c.children()
            ]  # the pool's workers are the forkserver's children
            if forkserver_children:
                forkserver_children[0].kill()
                killed.append(forkserver_children[0].pid)

    disturbed = evaluate(params, workers=2, chunk=1, progress=kill_a_worker)
    assert killed
    assert json.dumps(disturbed) == json.dumps(evaluate(params, workers=2, chunk=1))
