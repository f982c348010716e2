"""Who yields to whom: labelled conflicts (``conflicts``), the per-scene gamma oracle (``fit``) and its
calibration, and the yield test of a trained model (``yield_eval``)."""
