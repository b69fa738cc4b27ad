"""Studies over many runs (``tools/trials.py``): the grid, running it, its results file, the
aggregation over seeds and the report."""
