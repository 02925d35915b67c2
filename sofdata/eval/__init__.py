"""Closed-loop evaluation: policies built from training runs, rolled out on the benchmark, scored."""
