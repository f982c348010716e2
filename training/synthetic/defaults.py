"""The synthetic experiment's defaults (``resp data corridor``, ``train mlp``, ``eval mlp``, ``demo``), without
JAX: the CLI's parsers take them from here, ``training.synthetic.experiment`` runs with them."""

from __future__ import annotations

import dataclasses

DEFAULT_EPOCHS = {"continuous": 40, "discrete": 20}  # the paper's
DEFAULT_KL_WARMUP = 0.25  # fraction of all steps over which beta rises linearly from 0 to beta_max
# beta_max > 1 presses the aggregate posterior onto the Gaussian prior, which leaves less prior mass in regions
# that decode to gamma between the two modes (the measured effect: docs/measured.md, "Synthetic experiment").
DEFAULT_BETA_MAX = 2.0
DEFAULT_BATCH_SIZE = 32


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Sizes of ``resp demo`` (chosen to finish in a few minutes on 2 CPU cores)."""

    n_train: int = 6000
    n_test: int = 1000
    epochs: int = DEFAULT_EPOCHS["continuous"]
    batch_size: int = DEFAULT_BATCH_SIZE
    seed: int = 0
    samples_per_scene: int = 8
    progress: bool = True
