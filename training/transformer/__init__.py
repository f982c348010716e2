"""The transformer responsibility CVAE on recorded scenes: training (``train``), Table I's rollouts, metrics and
baselines, evaluation and plots."""
