"""sim.log.Log: growth and compaction keep the newest rows, contiguous and in order."""

import numpy as np

from sim.config import preset, with_changes
from sim.log import _SLOTS, COLUMNS, INDEX, SIGNALS, Log, fill_row
from sim.loop import init_state, step


def test_a_full_log_drops_its_oldest_half_and_keeps_the_newest_rows_in_order():
    params = with_changes(preset("paper").params, {"duration": 1.0})
    log = Log.with_capacity(3, max_rows=16)
    state, times = init_state(params), []
    for _ in range(53):
        state, outputs = step(state, None, params)
        log.record(outputs)
        times.append(outputs.t)
        t = log.column("t")
        assert min(len(times), 8) <= log.n <= 16 and len(log.data) <= 16
        np.testing.assert_array_equal(t, times[-log.n :])  # the newest rows, none skipped
    assert log.n == 8 + (53 - 17) % 8 + 1  # halved at records 17, 25, ..., 49
    assert times[0] not in log.column("t")
    grown = Log.with_capacity(2, max_rows=1_000)
    for _ in range(100):
        grown.record(outputs)
    assert grown.n == 100 and len(grown.data) == 128  # doubling below max_rows keeps all


def test_a_row_holds_what_each_signal_gives_alone():
    """fill_row reads a vector once for the entries that split it (eta into x..z and
    phi..psi, nu, the covariance diagonal, nu_d, tau): the row is still, column by column,
    what each SIGNALS getter gives on its own."""
    params = with_changes(preset("paper").params, {"duration": 1.0})
    state = init_state(params)
    for _ in range(30):
        state, outputs = step(state, None, params)
    row = np.full(len(COLUMNS), np.nan)
    fill_row(outputs, row)
    assert len(_SLOTS) < len(SIGNALS)  # some vectors are read once for two entries
    for names, _, get in SIGNALS:
        columns = row[INDEX[names[0]] : INDEX[names[-1]] + 1]
        np.testing.assert_array_equal(columns, np.atleast_1d(np.asarray(get(outputs), float)))
