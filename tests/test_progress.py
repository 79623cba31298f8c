"""Progress display: tqdm on a terminal, plain periodic lines elsewhere."""

from __future__ import annotations

import io

from posenoise.progress import LineProgress, format_seconds, progress_bar


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_lines_at_start_every_interval_and_end_with_the_time_left():
    out, clock = io.StringIO(), _Clock()
    bar = LineProgress(total=10, desc="tours", stream=out, interval_s=30.0, clock=clock)
    for _ in range(4):
        clock.t += 10.0  # 10 s per step
        bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "[progress] tours: 0/10 (0%), 0:00 elapsed"
    # the first update past 30 s: 3 of 10 done in 30 s, 7 left at 10 s each
    assert lines[1] == "[progress] tours: 3/10 (30%), 0:30 elapsed, ~1:10 left"
    assert lines[-1] == "[progress] tours: 4/10 (40%), 0:40 elapsed, ~1:00 left"
    assert len(lines) == 3


def test_a_resumed_loop_estimates_from_this_runs_rate():
    out, clock = io.StringIO(), _Clock()
    bar = LineProgress(total=100, initial=50, desc="VO forward epoch 6/10", stream=out, clock=clock)
    clock.t += 5.0
    bar.update(10)
    bar.close()  # 10 steps in 5 s, 40 left: 20 s
    assert out.getvalue().splitlines()[-1].endswith("60/100 (60%), 0:05 elapsed, ~0:20 left")


def test_iteration_counts_every_item_and_closes_once():
    out = io.StringIO()
    assert list(LineProgress(range(3), desc="x", stream=out)) == [0, 1, 2]
    lines = out.getvalue().splitlines()
    assert lines[-1].startswith("[progress] x: 3/3 (100%)") and len(lines) == 2


def test_a_terminal_gets_tqdm_a_log_gets_lines_quiet_gets_nothing():
    tty, log = _Tty(), io.StringIO()
    assert list(progress_bar(range(5), desc="a", stream=tty)) == list(range(5))
    assert "\r" in tty.getvalue() and "a: 100%" in tty.getvalue()  # tqdm redraws in place
    assert list(progress_bar(range(5), desc="a", stream=log)) == list(range(5))
    assert "\r" not in log.getvalue() and log.getvalue().startswith("[progress] a: 0/5")
    quiet = io.StringIO()
    assert list(progress_bar(range(5), desc="a", stream=quiet, enabled=False)) == list(range(5))
    assert quiet.getvalue() == ""


def test_format_seconds():
    assert (format_seconds(0), format_seconds(59.6), format_seconds(61), format_seconds(3725)) == \
        ("0:00", "1:00", "1:01", "1:02:05")
