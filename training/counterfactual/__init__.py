"""Counterfactual replays: one scene with changed responsibility (``replay``, ``replay_scene``, ``modes``), their
outcomes, the evaluation over every labelled conflict and its plots."""
