"""training/curves.py: a run's curves drawn from its log.jsonl."""
import json

import cv2
import numpy as np
import pytest

from training import curves


def _write_log(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def test_a_step_logged_twice_keeps_its_last_line(tmp_path):
    """A resume from a checkpoint older than the last logged step logs those steps again."""
    log = tmp_path / "log.jsonl"
    _write_log(log, [{"step": 0, "validation": {"score": 0.5}},
                     {"step": 10, "loss": 2.0}, {"step": 20, "loss": 1.5},
                     {"step": 20, "loss": 1.2}, {"step": 20, "validation": {"score": 0.6}}])
    losses, validations = curves.read_log(log)
    assert losses == {10: 2.0, 20: 1.2}
    assert {s: v["score"] for s, v in validations.items()} == {0: 0.5, 20: 0.6}
    with open(log, "a") as f:                 # a line the run is still writing
        f.write('{"step": 30, "lo')
    assert curves.read_log(log)[0] == {10: 2.0, 20: 1.2}


def test_running_median_looks_back_a_window():
    values = np.array([5.0, 1.0, 3.0, 100.0, 2.0])
    assert curves.running_median(values, window=3).tolist() == [5.0, 3.0, 3.0, 3.0, 3.0]


def test_cli_draws_a_matcher_run_and_refuses_a_missing_or_broken_log(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    by_t = {"t0.02": {"auc5": 60.0}, "t0.2": {"auc5": 58.0}}
    _write_log(run / "log.jsonl",
               [{"step": 0, "validation": {"score": 60.0, "by_threshold": by_t}}]
               + [{"step": s, "loss": 2.0 - s / 100} for s in range(10, 101, 10)]
               + [{"step": 100, "validation": {"score": 61.0, "by_threshold": by_t}}])
    assert curves.main([str(run)]) == 0
    assert cv2.imread(str(run / "curves.png")) is not None
    assert not (run / "curves.png.tmp").exists()
    assert curves.main([str(tmp_path / "nowhere")]) == 2
    (run / "log.jsonl").write_text('{"step": 1, "loss": 1.0}\n{"step": 2, "lo\n')
    assert curves.main([str(run), "--output", str(tmp_path / "b.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "no such log" in err[0] and "log.jsonl:2: not a JSON line" in err[1]
    assert not (tmp_path / "b.png").exists()


def test_an_empty_log_is_an_error_not_an_empty_picture(tmp_path):
    (tmp_path / "log.jsonl").write_text("")
    with pytest.raises(ValueError, match="nothing|no logged"):
        curves.plot_curves(tmp_path / "log.jsonl", tmp_path / "c.png")
    assert not (tmp_path / "c.png").exists()


def test_a_flat_score_gets_an_axis_of_its_own_and_steps_are_whole():
    """Every score 0 gave a ±1e-17 axis under a '1e-17' offset, and steps read 1.25, 1.75."""
    from matplotlib.figure import Figure
    ax = Figure().subplots()
    ax.plot([0, 1, 2, 3], [0.0, 0.0, 0.0, 0.0])
    curves._axes(ax, "score")
    assert ax.get_ylim() == pytest.approx((-0.01, 0.01))
    ticks = ax.xaxis.get_major_locator().tick_values(0, 3)
    assert all(float(t).is_integer() for t in ticks)
