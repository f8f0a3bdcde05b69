"""A long run's course (benchmark/stats.py, and benchmark/inspect_runs/curve_course.py's windows) on a curve whose answer is known by hand."""

from benchmark import stats
from benchmark.inspect_runs import curve_course

# (step at which an episode ended, its return)
CURVE = [(50, 10.0), (150, 20.0), (160, 40.0), (250, 30.0), (420, 5.0)]


def test_window_means_leave_out_the_first_window_and_mark_an_empty_one():
    # [100, 200): 20 and 40; [200, 300): 30; [300, 400): none; [400, 500): 5
    assert curve_course.windows(CURVE, 100, 500) == [30.0, 30.0, None, 5.0]


def test_lowest_running_mean_counts_only_the_means_ending_after_the_step():
    # means of two episodes, by the step of their second: 15 (150), 30 (160), 35 (250), 17.5 (420)
    assert stats.lowest_run(CURVE, 2, 150) == 15.0
    assert stats.lowest_run(CURVE, 2, 151) == 17.5
    assert stats.lowest_run(CURVE, 2, 421) is None
