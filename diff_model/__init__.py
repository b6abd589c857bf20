"""diff_model: the DiFF network (KAN-attention encoder, Doppler-informed conditional flow
matching) trained on mmflow shards. Reads data only through mmflow_data.shards."""
__version__ = "0.1.0"
