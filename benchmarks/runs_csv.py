"""Reading a run's progress.csv, shared by the scripts that plot runs (plot_seeds.py, compare_arms.py) and by
sweep.py: `read_progress` gives its rows as the scripts wrote them (one dict of strings per row, an empty string
where a row has no value in a column, e.g. an eval column between evaluations), and `first_reaching` the first
evaluation at or above a threshold. A committed copy of a run's progress.csv (seed<N>.csv beside its figure)
reads the same."""

import csv


def read_progress(path):
    """The rows of a run's progress.csv (or a copy of it): a list of {column: string}, in the order written."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def first_reaching(points, threshold):
    """The first of `points`, tuples (global_step, ..., value) in step order, whose value (the last item) is >=
    threshold; None if none is."""
    return next((p for p in points if p[-1] >= threshold), None)
