"""``python -m pipelines.benchmark``: the benchmark's command line (``run.main``)."""

from pipelines.benchmark.run import main

main()
