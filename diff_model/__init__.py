"""diff_model: the DiFF network (KAN-attention encoder, Doppler-informed conditional flow
matching) trained on mmflow shards. Reads data only through mmflow_data.shards; writes
through mmflow_data.files and reports errors through mmflow_data.errors."""

__version__ = "0.1.0"
