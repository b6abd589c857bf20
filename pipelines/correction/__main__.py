"""``python -m pipelines.correction``: the recipe's command line (``run.main``)."""

from pipelines.correction.run import main

main()
