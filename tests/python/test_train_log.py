"""The training log's time cap: --max-minutes caps a whole run, a resumed run's earlier segments included; a
baseline's cap is CPU time, so a pause is not charged."""

import time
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


def test_the_cpu_clock_counts_each_segments_cpu_seconds_or_its_wall_seconds_where_it_logs_none():
    rows = [{"elapsed_s": "30"}, {"elapsed_s": "60"},  # a segment logged before CPU time was: 60 s of wall clock
            {"elapsed_s": "20", "cpu_s": "9"}, {"elapsed_s": "40", "cpu_s": "18"}]  # a crowded one: 18 CPU s in 40
    assert logged_seconds(rows, "cpu_s") == 78.0 and logged_seconds(rows) == 100.0


def test_training_summary_reads_minutes_of_one_core_and_names_their_clock(tmp_path):
    from r2diff.evaluation.suite import training_summary

    rows = ["iteration,loss,val_loss,s_per_it,elapsed_s,cpu_s", "100,1,0.5,1,600,300", "200,1,0.5,1,1200,600"]
    (tmp_path / LOG_CSV).write_text("\n".join(rows) + "\n")
    assert {k: training_summary(str(tmp_path))[k] for k in ("minutes", "clock")} == {"minutes": 10.0, "clock": "cpu"}
    (tmp_path / LOG_CSV).write_text("\n".join(rows + ["50,1,0.5,1,300,"]) + "\n")  # a resumed segment without
    assert {k: training_summary(str(tmp_path))[k] for k in ("minutes", "clock")} == {"minutes": 15.0, "clock": "cpu and wall"}


def _fit(out, max_minutes: float, step=lambda: 0.5, iterations=50, first=10):
    opts = SimpleNamespace(iterations=iterations, checkpoint_every=100, max_minutes=max_minutes, progress=False, lr=1e-3)
    saved = []
    result = fit(opts, out, first, step, saved.append, None, "test")
    return result.iteration, saved


def _busy(seconds: float) -> float:
    """One step that computes for `seconds` of CPU time."""
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass
    return 0.5


def test_a_baselines_cap_charges_cpu_time_not_the_wall_clock_of_a_pause(tmp_path):
    # A 0.5 s cap: ten steps that wait 0.2 s each (as a paused or crowded process does) spend 2 s of wall clock and
    # almost no CPU time, so the run trains all of them; steps that compute 0.2 s each stop it after the third.
    (tmp_path / "waits").mkdir(), (tmp_path / "computes").mkdir()
    assert _fit(tmp_path / "waits", 0.5 / 60, step=lambda: time.sleep(0.2) or 0.5, iterations=10, first=0) == (10, [10])
    assert _fit(tmp_path / "computes", 0.5 / 60, step=lambda: _busy(0.2), iterations=10, first=0) == (3, [3])


def test_a_resumed_run_stops_when_its_earlier_segments_used_the_cap(tmp_path):
    _earlier_segment(tmp_path, seconds=120.0)
    # 120 s logged before the kill, a 2-minute cap: the resumed run stops (with a checkpoint) after one step.
    assert _fit(tmp_path, max_minutes=2.0) == (11, [11])


def test_a_resumed_run_with_cap_left_trains_to_its_iterations(tmp_path):
    _earlier_segment(tmp_path, seconds=120.0)
    assert _fit(tmp_path, max_minutes=3.0) == (50, [50])
