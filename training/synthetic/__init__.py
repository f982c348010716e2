"""The synthetic corridor experiment (``resp demo``): its defaults (no JAX: the CLI parsers read them), the run,
evaluation against the true law, plots, and the synthetic crossing order."""
