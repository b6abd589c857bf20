"""End-to-end recipes that chain mmflow_data and diff_model."""
