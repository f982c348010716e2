"""scenarios package of resp."""
