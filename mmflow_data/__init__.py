"""mmflow_data: raw mmBody radar recordings to ground-truth human motion flow shards."""

__version__ = "0.1.0"
