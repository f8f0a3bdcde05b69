"""The report and the stored results it reads (issue 44, rows 5-7): a result cut short or holding a
non-finite number stops the report, naming the file, with REPRODUCTION.md and the figures as they were,
unless --unreadable-as-missing counts it as a run not made (and the report says which); a tuning
summary cut short is one line, not a traceback in every command."""

import contextlib
import io
import json
import os
import shutil

import pytest

from benchmark import claims, reproduce, tune

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from test_drivers import fake_results  # noqa: E402, F401


def _main(results, report, *extra):
    out, err = io.StringIO(), io.StringIO()
    argv = ["fig6", "--budget", "local", "--results-dir", str(results), "--report", str(report), "--no-run", *extra]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = reproduce.main(argv)
    return rc, out.getvalue(), err.getvalue()


def _spoil(path, how):
    with open(path) as f:
        text = f.read()
    if how == "cut":
        text = text[: len(text) // 2]
    else:  # a return of the curve replaced by NaN, Infinity or a number past float's range
        result = json.loads(text)
        result["curve"][3][1] = "@"
        text = json.dumps(result).replace('"@"', how)
    with open(path, "w") as f:
        f.write(text)


@pytest.mark.parametrize("how", ["NaN", "1e999", "cut"])
def test_a_stored_result_cut_short_or_not_finite_stops_the_report_naming_it(fake_results, tmp_path, how):  # noqa: F811
    results, runs = fake_results
    report = tmp_path / "R.md"
    rc, _, _ = _main(results, report)
    assert rc == 0
    figures = {p: os.path.getmtime(p) for p in (results / "fig6" / "local").glob("*.png")}
    assert figures
    before = report.read_text()
    bad = runs[2].path(str(results))
    _spoil(bad, how)
    rc, out, err = _main(results, report)
    assert rc == 1
    (line,) = err.strip().splitlines()
    assert line.startswith(f"error: {bad} is not a readable result (") and "--unreadable-as-missing" in line
    assert ("non-finite number" in line) == (how != "cut")
    assert report.read_text() == before
    assert {p: os.path.getmtime(p) for p in (results / "fig6" / "local").glob("*.png")} == figures


def test_unreadable_as_missing_counts_the_run_as_not_made_and_the_report_names_it(fake_results, tmp_path):  # noqa: F811
    results, runs = fake_results
    bad = runs[0].path(str(results))
    _spoil(bad, "NaN")
    rc, out, err = _main(results, tmp_path / "R.md", "--unreadable-as-missing")
    assert rc == 0, out + err
    assert err.strip().splitlines() == [
        f"warning: {bad} is not a readable result (a non-finite number (NaN) in it); counted as missing"
    ]
    text = (tmp_path / "R.md").read_text()
    assert f"{len(runs) - 1} of {len(runs)} runs stored" in text
    assert f"`{os.path.relpath(bad, results)}` (a non-finite number (NaN) in it)" in text
    assert "nan" not in text.split("Counted as runs not made")[0].lower()  # no statistic of it


def test_a_tuning_summary_cut_short_is_one_line_naming_it(tmp_path):
    tune_dir = tmp_path / "tune"
    shutil.copytree(tune.TUNE_DIR, tune_dir)
    path = tune.study_paths(str(tune_dir), "local", "paper", "CartPole-v1", "fwvpo")[1]
    with open(path) as f:
        text = f.read()
    with open(path, "w") as f:
        f.write(text[: len(text) // 3])
    # the claims read every study's choice when they are built: each of reproduce.py's commands, --list too
    for read in (lambda: claims.build_claims(str(tune_dir)), lambda: reproduce.tuning_lines(str(tune_dir))):
        with pytest.raises(SystemExit) as e:
            read()
        assert str(e.value.code).startswith(f"error: {path} is not a readable tuning summary (JSONDecodeError")
        assert "\n" not in str(e.value.code)
    os.remove(path)
    assert "FWVPO" not in {a.tunes for a in claims.build_claims(str(tune_dir))["fig5"].arms if a.label.endswith("tuned")}
