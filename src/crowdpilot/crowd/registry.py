"""Crowd models by name, as the CLI and the tasks address them.

>>> sorted(MODEL_NAMES)
['continuum', 'gremlins', 'social-force']
"""

from __future__ import annotations

from importlib import import_module

from crowdpilot.crowd.base import CrowdModel

#: Model name -> "module:ClassName" (imported lazily so a missing optional piece fails late).
_MODELS: dict[str, str] = {
    "continuum": "crowdpilot.crowd.continuum:ContinuumCrowdsModel",
    "gremlins": "crowdpilot.crowd.gremlins:GremlinsModel",
    "social-force": "crowdpilot.crowd.social_force:SocialForceModel",
}
MODEL_NAMES: tuple[str, ...] = tuple(_MODELS)


def make_model(name: str) -> CrowdModel:
    """Build the crowd model called ``name`` with its default configuration.

    Accepts ``social_force`` as an alias of ``social-force``.

    Raises:
        ValueError: ``name`` is not a known model.
    """
    key = name.replace("_", "-")
    if key not in _MODELS:
        raise ValueError(f"unknown crowd model {name!r}; choose one of {', '.join(MODEL_NAMES)}")
    module, cls = _MODELS[key].split(":")
    model: CrowdModel = getattr(import_module(module), cls)()
    return model
