"""The names of the core's choices (desired policies, gamma activations, CBF kinds, solvers, objectives), without
JAX: the CLI builds its parsers (``choices=``) from this module, so ``resp ... --help`` and every refused input
answer before JAX is imported. The modules that implement each choice import their table from here (one spelling)."""

DESIRED_POLICIES = ("linear_feedback", "constant_velocity", "constant_acceleration", "constant_turn_rate", "free_flow")
ACTIVATIONS = ("none", "softmax", "clip0", "clip_neg_beta", "tanh", "exp")
CBF_KINDS = ("distance", "collision_cone", "collision_cone_horizon", "braking", "conflict_point")
SOLVERS = ("structured", "qpax")
DEFAULT_SOLVER = "structured"
# Filter objectives of the oracle (training.oracle): the paper's, and gamma acting only through binding rows.
OBJECTIVES = ("paper", "constraint_only")
