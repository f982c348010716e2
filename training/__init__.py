"""training package of resp."""
