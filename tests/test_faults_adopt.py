"""adopt.py's input (issue 44, row 10): a summary holding a NaN or a string in a curve, a JSON value that
is no summary, and a summary stored already under the other base are refused in one line, nothing written."""

import contextlib
import io
import json
import os

import pytest

from benchmark import adopt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from test_horizons import summary  # noqa: E402


def _adopt(path, results, base):
    err = io.StringIO()
    argv = [path, "--budget", "long", "--summary-base", base, "--results-dir", str(results)]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = adopt.main(argv)
    return rc, err.getvalue().strip().splitlines()


def _written(results):
    return sorted(str(p.relative_to(results)) for p in results.rglob("*.json")) if results.exists() else []


@pytest.mark.parametrize(
    "spoil, problem",
    [
        (
            lambda text: text.replace('"curve": [[', '"curve": [[1, NaN], [', 1),
            "not a readable summary (a non-finite number (NaN) in it)",
        ),
        (
            lambda text: text.replace('"curve": [[', '"curve": [[1, "480"], [', 1),
            'not a learning.py summary (seed 1\'s curve holds [1, "480"]',
        ),
        (lambda text: json.dumps([json.loads(text)]), "not a learning.py summary (a JSON list, not an object)"),
        (lambda text: text[: len(text) // 2], "not a readable summary (Expecting value"),
    ],
)
def test_a_summary_with_a_bad_number_or_no_summary_at_all_is_refused_in_one_line(tmp_path, spoil, problem):
    path = summary(tmp_path, "ppo.py", 3_000_000, [], lambda s: 480, "ppo_CartPole-v1_a.json")
    with open(path) as f:
        text = spoil(f.read())
    with open(path, "w") as f:
        f.write(text)
    rc, lines = _adopt(path, tmp_path / "results", "paper")
    assert rc == 1 and len(lines) == 1 and lines[0].startswith(f"refused: {os.path.relpath(path, ROOT)}: {problem}")
    assert _written(tmp_path / "results") == []


def test_a_summary_stored_under_one_base_is_refused_under_the_other(tmp_path):
    path = summary(tmp_path, "ppo.py", 3_000_000, [], lambda s: 480, "ppo_CartPole-v1_a.json")
    results = tmp_path / "results"
    assert _adopt(path, results, "paper") == (0, [])
    stored = _written(results)
    assert stored and all("paper__" in p for p in stored)
    rc, lines = _adopt(path, results, "cleanrl")
    assert rc == 1 and len(lines) == 1
    assert lines[0].startswith(f"refused: {os.path.relpath(path, ROOT)}: its runs are stored already under base paper (")
    assert _written(results) == stored
