"""``python -m pipelines.mmbody_recipe``: the recipe's command line (``run.main``)."""

from pipelines.mmbody_recipe.run import main

main()
