"""Reusable benchmarks of the plugin (speed, latency, expert success), run from the repository root as
``python -m benchmarks.<name>``; their results are in ``benchmarks/results/``. `benchmarks.report` is the helper
they and the experiments (``experiments/``) share."""
