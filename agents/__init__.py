"""agents package of resp: policies and model architectures (Equinox modules); imports only resp_env.

- ``agents.mlp_cvae``: the MLP responsibility CVAE of the synthetic experiment.
- ``agents.checkpoint``: save/load models (Equinox leaves + JSON config) without the training stack.
"""
