"""benchmark/cost/same_learning.py, the seeds check of a speed change, on hand-made learning.py summaries:
the same curves are the same learning; curves every one of which lies above the others' are not."""

import json

import pytest

from benchmark.cost import same_learning


def summary(tmp_path, name, levels, script="fwvpo_ppo.py"):
    """A summary whose seed i's episodes, every 2,000 steps, all return levels[i]."""
    seeds = {
        str(i + 1): dict(curve=[[step, level] for step in range(2000, 100_001, 2000)], commit="abc1234")
        for i, level in enumerate(levels)
    }
    path = tmp_path / name
    path.write_text(json.dumps(dict(script=script, env_id="CartPole-v1", total_timesteps=100_000, extra=[], seeds=seeds)))
    return str(path)


def test_the_same_curves_are_the_same_learning(tmp_path, capsys):
    levels = [300, 350, 400, 450, 500]
    assert same_learning.main([summary(tmp_path, "b.json", levels), summary(tmp_path, "a.json", levels), "--reps", "500"]) == 0
    assert "P(after > before) = 0.50" in capsys.readouterr().out


def test_every_seed_after_above_every_seed_before_is_not(tmp_path, capsys):
    before = summary(tmp_path, "b.json", [100, 110, 120, 130, 140])
    after = summary(tmp_path, "a.json", [300, 310, 320, 330, 340])
    assert same_learning.main([before, after, "--reps", "500"]) == 1
    out = capsys.readouterr().out
    assert "P(after > before) = 1.00 [1.00, 1.00]" in out and "p = 0.00397 above" in out  # 1 / C(10, 5)


def test_summaries_of_two_experiments_are_refused(tmp_path):
    before = summary(tmp_path, "b.json", [1, 2, 3])
    after = summary(tmp_path, "a.json", [1, 2, 3], script="bnn_kl_ppo.py")
    with pytest.raises(SystemExit, match="differ in script"):
        same_learning.main([before, after])


def test_seeds_compares_those_seeds_of_summaries_that_hold_more(tmp_path, capsys):
    """Ten seeds before, five after: --seeds 1-5 compares five against five (the other five, far below, left out);
    a seed a summary lacks is refused."""
    before = summary(tmp_path, "b.json", [300, 350, 400, 450, 500, 0, 0, 0, 0, 0])
    after = summary(tmp_path, "a.json", [300, 350, 400, 450, 500])
    with pytest.raises(SystemExit, match="other seeds"):
        same_learning.main([before, after, "--reps", "500"])
    assert same_learning.main([before, after, "--reps", "500", "--seeds", "1", "2", "3", "4", "5"]) == 0
    assert "P(after > before) = 0.50" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="holds no seed 6"):
        same_learning.main([before, after, "--seeds", "5", "6"])
