"""The paper recipe on a real mmBody download: ``plan``, ``run`` (prepare, train, evaluate into
results.json) and ``render`` (report.md from that file). ``python -m pipelines.mmbody_recipe``."""
