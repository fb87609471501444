"""Evaluation of navigation policies: metrics over recorded episodes and an episode runner.

* :mod:`crowdpilot.evaluation.metrics`: pure functions (units, 95% CIs, stable JSON keys);
* :mod:`crowdpilot.evaluation.runner`: plays a batched policy and records episodes.
"""

from crowdpilot.evaluation.metrics import METRIC_KEYS, EpisodeRecord, summarize
from crowdpilot.evaluation.runner import evaluate_policy, record_episodes

__all__ = ["METRIC_KEYS", "EpisodeRecord", "evaluate_policy", "record_episodes", "summarize"]
