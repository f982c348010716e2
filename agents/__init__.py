"""agents package of resp."""
