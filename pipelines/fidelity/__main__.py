"""``python -m pipelines.fidelity``: the recipe's command line (``run.main``)."""

from pipelines.fidelity.run import main

main()
