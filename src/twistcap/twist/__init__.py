"""twist stage."""
