"""``python -m pipelines.tracks``: the recipe's command line (``run.main``)."""

from pipelines.tracks.run import main

main()
