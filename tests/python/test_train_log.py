"""The training log's wall-clock cap: --max-minutes caps a whole run, a resumed run's earlier segments included."""

from types import SimpleNamespace

from r2diff.baselines.fit import CSV_FIELDS, fit
from r2diff.model.train_log import LOG_CSV, append_csv, logged_seconds


def _earlier_segment(out, seconds: float, iterations: int = 10) -> None:
    """A log as a run killed after `iterations` steps of `seconds` leaves it (its checkpoint at the last one)."""
    rows = [{"iteration": i, "loss": "1", "val_loss": "", "s_per_it": "1", "elapsed_s": f"{seconds * i / iterations:.1f}"}
            for i in range(1, iterations + 1)]
    append_csv(out / LOG_CSV, rows, CSV_FIELDS)


def test_logged_seconds_sums_the_segments_of_a_resumed_run():
    rows = [{"elapsed_s": s} for s in ("10", "20", "30", "5", "15", "2", "4")]  # three processes: 30 + 15 + 4 s
    assert logged_seconds(rows) == 49.0
    assert logged_seconds([]) == 0.0


def _fit(out, max_minutes: float):
    opts = SimpleNamespace(iterations=50, checkpoint_every=100, max_minutes=max_minutes, progress=False, lr=1e-3)
    saved = []
    result = fit(opts, out, 10, lambda: 0.5, saved.append, None, "test")
    return result.iteration, saved


def test_a_resumed_run_stops_when_its_earlier_segments_used_the_cap(tmp_path):
    _earlier_segment(tmp_path, seconds=120.0)
    # 120 s logged before the kill, a 2-minute cap: the resumed run stops (with a checkpoint) after one step.
    assert _fit(tmp_path, max_minutes=2.0) == (11, [11])


def test_a_resumed_run_with_cap_left_trains_to_its_iterations(tmp_path):
    _earlier_segment(tmp_path, seconds=120.0)
    assert _fit(tmp_path, max_minutes=3.0) == (50, [50])
