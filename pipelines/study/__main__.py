"""``python -m pipelines.study``: the study's command line (``run.main``)."""

from pipelines.study.run import main

main()
