"""What a run means: the in-process runner, run reports, benchmarks and Monte Carlo campaigns."""
