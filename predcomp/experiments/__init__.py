"""Experiments on top of the loop: batches and traffic contexts, statistics and the report,
the paper's reproduction chain (tuning, robustness, regimes, loop gain), figures and the
benchmarks."""
