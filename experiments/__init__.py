"""One-off research experiments (each module's docstring: the question it asked and what it measured), run from the
repository root as ``python -m experiments.<name>``; their results are in ``experiments/results/`` and
``experiments/README.md`` tabulates them."""
