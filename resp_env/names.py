"""The names of the core's choices (desired policies, gamma activations, CBF kinds, solvers, objectives), without
JAX: the CLI builds its parsers (``choices=``) from this module, so ``resp ... --help`` and every refused input
answer before JAX is imported. The modules that implement each choice import their table from here (one spelling)."""

DESIRED_POLICIES = ("linear_feedback", "constant_velocity", "constant_acceleration", "constant_turn_rate", "free_flow",
                    "lane_following")
ACTIVATIONS = ("none", "softmax", "clip0", "clip_neg_beta", "tanh", "exp")
CBF_KINDS = ("distance", "collision_cone", "collision_cone_horizon", "braking", "conflict_point")
SOLVERS = ("structured", "qpax")
DEFAULT_SOLVER = "structured"
# Filter objectives (resp_env.filter): the paper's; gamma shrinking only the along-track part of u_des; gamma acting
# only through binding rows.
OBJECTIVES = ("paper", "constraint_only", "along_track")
# Short spellings a KIND@GAIN option accepts (parse_kind_gain).
CBF_KIND_ABBREVIATIONS = {"cone": "collision_cone", "horizon": "collision_cone_horizon"}


def parse_kind_gain(text: str, option: str = "--cbf", gain_required: bool = False) -> tuple[str, float]:
    """The one ``KIND@GAIN`` parser: ``"distance@4"`` -> ``("distance", 4.0)``; ``"cone"`` / ``"horizon"``
    abbreviate the cone kinds; without ``@GAIN`` the gain is 1.0 unless ``gain_required``. ``ValueError`` naming
    ``option`` for an unknown kind or a gain that is not a positive finite number."""
    kind, sep, gain = text.strip().partition("@")
    kind = CBF_KIND_ABBREVIATIONS.get(kind.strip(), kind.strip())
    if kind not in CBF_KINDS:
        raise ValueError(f"{option} {text!r}: unknown CBF kind {kind!r}; choose one of {', '.join(CBF_KINDS)}")
    if not sep:
        if gain_required:
            raise ValueError(f"{option} {text!r} is not KIND@GAIN (e.g. {kind}@1)")
        return kind, 1.0
    try:
        value = float(gain)
    except ValueError:
        value = float("nan")
    if not (value > 0 and value != float("inf")):
        raise ValueError(f"{option} {text!r}: the gain after @ must be a positive number")
    return kind, value
