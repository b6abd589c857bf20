"""``python -m pipelines.demo``: the demo's command line (``run.main``)."""

from pipelines.demo.run import main

main()
