"""The one reader of a run's logged scalars: what the tensorboard event files of a run folder hold, every
tag as its (step, value) pairs in the order they were logged. The benchmarks read runs only through it."""


def read_scalars(run_dir: str) -> dict:
    """{tag: [(step, value), ...]} of a run folder; {} for a folder with no scalars logged yet."""
    # imported here: tensorboard takes a second to import, and most users of this package's modules read no run
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags().get("scalars", [])}
