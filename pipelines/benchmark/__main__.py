"""``python -m pipelines.benchmark``: the benchmark's command line (``cli.main``)."""

from pipelines.benchmark.cli import main

main()
