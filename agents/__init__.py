"""agents package of resp: policies and model architectures (Equinox modules); imports only resp_env.

- ``agents.mlp_cvae``: the MLP responsibility CVAE of the synthetic experiment.
- ``agents.policies``: policies for the simulator (desired, fixed gamma, learned responsibility CVAE, direct
  control) and the closed-loop rollout that carries their state.
- ``agents.checkpoint``: save/load models (Equinox leaves + JSON config) without the training stack.
"""
