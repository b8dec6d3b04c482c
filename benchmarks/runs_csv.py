"""Reading a run's progress.csv, shared by the scripts that plot runs (plot_seeds.py, compare_arms.py) and by
sweep.py: `read_progress` gives its rows as the scripts wrote them (one dict of strings per row, an empty string
where a row has no value in a column, e.g. an eval column between evaluations), and `first_reaching` the first
evaluation at or above a threshold. A committed copy of a run's progress.csv (seed<N>.csv beside its figure)
reads the same."""

import csv
import io


def read_progress(path):
    """The rows of a run's progress.csv (or a copy of it): a list of {column: string}, in the order written. A last
    row cut short (a copy taken while the run wrote it, a file truncated) is left out, not read as numbers it lacks."""
    with open(path, newline="") as f:
        text = f.read()
    text = text[: text.rfind("\n") + 1]  # the rows the writer ended; a run writes each with its line end
    return [r for r in csv.DictReader(io.StringIO(text)) if None not in r and None not in r.values()]


def first_reaching(points, threshold):
    """The first of `points`, tuples (global_step, ..., value) in step order, whose value (the last item) is >=
    threshold; None if none is."""
    return next((p for p in points if p[-1] >= threshold), None)
