"""agents package of resp: model architectures (Equinox modules) and policies; imports only resp_env.

Public names (imported on first use, so ``import agents`` is cheap):

- models: ``ResponsibilityModel`` (the one interface), ``Prediction``, ``filter_from_dict``, ``MLPCVAE`` /
  ``MLPCVAEConfig`` (synthetic experiment), ``TransformerCVAE`` / ``TransformerCVAEConfig`` (sequence model and
  its direct-u baseline);
- checkpoints: ``save_model``, ``load_model``, ``load_run_model``, ``MODEL_KINDS``;
- policies: ``DesiredControlPolicy``, ``FixedGammaPolicy``, ``ResponsibilityCVAEPolicy``, ``DirectControlPolicy``,
  ``GammaOverride``, ``History``, ``load_policy``, ``policy_from_model``.

See docs/api.md.
"""

from __future__ import annotations

from resp_env.lazy import lazy_exports

_EXPORTS = {
    "ResponsibilityModel": "agents.model",
    "Prediction": "agents.model",
    "filter_from_dict": "agents.config",
    "MLPCVAE": "agents.mlp_cvae",
    "MLPCVAEConfig": "agents.mlp_cvae",
    "TransformerCVAE": "agents.transformer_cvae",
    "TransformerCVAEConfig": "agents.transformer_cvae",
    "save_model": "agents.checkpoint",
    "load_model": "agents.checkpoint",
    "load_run_model": "agents.checkpoint",
    "MODEL_KINDS": "agents.checkpoint",
    "DesiredControlPolicy": "agents.policies",
    "FixedGammaPolicy": "agents.policies",
    "ResponsibilityCVAEPolicy": "agents.policies",
    "DirectControlPolicy": "agents.policies",
    "GammaOverride": "agents.policies",
    "History": "agents.policies",
    "load_policy": "agents.policies",
    "policy_from_model": "agents.policies",
}

__all__, __getattr__, __dir__ = lazy_exports("agents", _EXPORTS)
