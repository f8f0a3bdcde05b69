"""What the tuning studies chose, read from their stored summaries: where a study's journal and summary lie
under benchmark/results/tune/<budget>/, and the flags of a finished study's best trial. Data for the claims
(their `tuned` arms), kept apart from benchmark/tune.py, which runs the studies, so that the claims import no tool."""

import json
import os
from typing import Optional, Tuple

from benchmark import RESULTS, ROOT

TUNE_DIR = os.path.join(RESULTS, "tune")


def study_paths(results_dir: str, budget: str, base: str, env_id: str, slug: str) -> Tuple[str, str]:
    stem = os.path.join(results_dir, budget, f"{base}__{env_id}__{slug}")
    return stem + ".journal.jsonl", stem + ".json"


def tuned_flags(
    arm_label: str, env_id: str, budget: str = "local", base: str = "paper", results_dir: str = TUNE_DIR
) -> Optional[Tuple[str, ...]]:
    """The flags of the best finished trial of that arm's study, once the study holds all its
    trials; None while it does not (no study stored, or one not finished)."""
    slug = "".join(c if c.isalnum() else "-" for c in arm_label).strip("-").lower()
    summary = read_summary(study_paths(results_dir, budget, base, env_id, slug)[1])
    if summary is None or not summary["complete"] or not summary["best"]:
        return None
    return tuple(summary["best"]["flags"])


def read_summary(path: str) -> Optional[dict]:
    """A study's stored summary, None when there is none; one line naming the file when it cannot be read,
    as every claim that reads its choice (and so every reproduce.py command) stops there."""
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            summary = json.load(f)
        if not isinstance(summary, dict) or not isinstance(summary.get("trials"), list):
            raise ValueError("not a study's summary")
        best = summary.get("best")
        if "complete" not in summary or not (best is None or isinstance(best, dict) and isinstance(best.get("flags"), list)):
            raise ValueError("no complete and best fields")
    except (OSError, UnicodeDecodeError, ValueError) as e:
        shown = os.path.relpath(path, ROOT) if path.startswith(ROOT) else path
        raise SystemExit(
            f"error: {shown} is not a readable tuning summary ({type(e).__name__}: {e}); restore it from git, or "
            "remove it and run its study's tune.py command again, which writes it anew from the journal beside it"
        )
    return summary


# ----------------------------------------------------------------------------- command line
