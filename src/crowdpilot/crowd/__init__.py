"""Crowd models behind one interface (:class:`~crowdpilot.crowd.base.CrowdModel`)."""

from crowdpilot.crowd.base import CrowdModel
from crowdpilot.crowd.population import Population
from crowdpilot.crowd.state import CrowdState, ExternalAgents

__all__ = ["CrowdModel", "CrowdState", "ExternalAgents", "Population"]
