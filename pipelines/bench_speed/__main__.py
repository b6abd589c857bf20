"""``python -m pipelines.bench_speed``: the speed benchmark's command line (``run.main``)."""

from pipelines.bench_speed.run import main

main()
