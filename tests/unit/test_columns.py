"""The streamed per-step record: the .npz it writes holds the very bits np.array would give the rows as lists."""

from __future__ import annotations

import numpy as np
import pytest

from bus_schema import columns
from bus_schema.columns import ColumnLog

SHAPES = {"t": (), "x": (6,), "mode": (), "latency": ()}


def rows(n: int) -> list[dict]:
    rng = np.random.default_rng(n)
    return [{"t": 0.01 * k, "x": rng.normal(size=6), "mode": k % 3, "latency": float("nan") if k % 2 else 1e-3 * k}
            for k in range(n)]


@pytest.mark.parametrize("n", [1, 4, 5, 11])
def test_the_npz_is_what_arrays_of_the_lists_would_be_across_block_boundaries(tmp_path, monkeypatch, n):
    monkeypatch.setattr(columns, "BLOCK", 4)  # blocks end mid-run, at the end, and not at all
    log = ColumnLog(tmp_path / "record.npz", SHAPES)
    for row in rows(n):
        log.append(**row)
    log.close()
    got = np.load(tmp_path / "record.npz")
    for name in SHAPES:
        want = np.array([row[name] for row in rows(n)])
        assert got[name].dtype == want.dtype and got[name].shape == want.shape
        assert got[name].tobytes() == want.tobytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record.npz"]  # the block files are gone


def test_a_log_without_rows_writes_empty_columns_of_their_shape(tmp_path):
    log = ColumnLog(tmp_path / "record.npz", SHAPES)
    log.close()
    got = np.load(tmp_path / "record.npz")
    assert got["x"].shape == (0, 6) and got["t"].shape == (0,)


def test_a_log_without_a_path_keeps_nothing_and_a_row_of_the_wrong_shape_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(columns, "BLOCK", 2)
    null = ColumnLog(None, SHAPES)
    for row in rows(5):
        null.append(**row)
    null.close()
    assert null.rows == 5
    log = ColumnLog(tmp_path / "record.npz", SHAPES)
    log.append(t=0.0, x=np.zeros(5), mode=0, latency=0.0)
    with pytest.raises(ValueError, match="column x holds rows of shape"):
        log.append(t=0.0, x=np.zeros(5), mode=0, latency=0.0)


def test_the_estimates_of_a_restarted_estimator_are_merged_in_step_order_each_step_once(tmp_path):
    """Each estimator process writes its own file; the run's estimates.npz takes them in the order of their first
    step, a step two of them hold once (the first), and removes them. No file at all: an empty table."""
    from deploy.run.ground import merge_estimates
    from services.estimator.spec import ESTIMATES_COLUMNS, estimates_file

    def write(pid: int, ks: range) -> None:
        log = ColumnLog(estimates_file(str(tmp_path / "estimates.npz"), pid), ESTIMATES_COLUMNS)
        for k in ks:
            log.append(k=k, x=np.full(6, float(pid)), sigma=np.full(6, 0.1))
        log.close()

    merge_estimates(tmp_path)
    assert len(np.load(tmp_path / "estimates.npz")["k"]) == 0
    write(900, range(5, 9))  # the replacement, started at step 5: a lower pid, so listed first
    write(7000, range(0, 7))  # the first estimator, up to step 6 (5 and 6 again in the replacement)
    merge_estimates(tmp_path)
    est = np.load(tmp_path / "estimates.npz")
    assert est["k"].tolist() == list(range(9))
    assert est["x"][:, 0].tolist() == [7000.0] * 7 + [900.0] * 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["estimates.npz"]
