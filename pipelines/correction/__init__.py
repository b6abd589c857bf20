"""What the flow network does to its track start (``diff_model.evaluation.correction``), for trained temporal runs."""
