"""The reproduction benchmark: ``run`` trains, predicts and scores into results.json;
``render`` writes its report from that file alone. ``python -m pipelines.benchmark``."""
