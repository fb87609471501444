"""Inverse reinforcement learning for crowd navigation (Henry, Vollmer, Ferris & Fox, ICRA 2010).

* :mod:`.lattice`: (cell, heading) state lattice with sparse moves.
* :mod:`.features`: per-transition crowd features and a registry.
* :mod:`.maxent`: MaxEnt IRL (Ziebart et al. 2008), fixed horizon, absorbing goal.
* :mod:`.local`: locally observable dynamic IRL (one demo -> many local demos).
* :mod:`.astar`: A* / Dijkstra planner with the learned costs.
* :mod:`.traces`: pedestrian traces recorded from a crowd run, file format and loader.
* :mod:`.crowd_planner`: the robot planning and walking inside a live crowd.
* :mod:`.pipeline`: learn from traces, evaluate against the shortest path.
* :mod:`.render` and :mod:`.cli`: pictures and the ``crowdpilot irl`` commands.
"""

from crowdpilot.irl.astar import Plan, UnreachableGoalError, astar, cost_to_go, dijkstra
from crowdpilot.irl.features import (
    DEFAULT_FEATURES,
    FeatureDef,
    FeatureSet,
    FieldContext,
    LatticeFeatures,
    clearance_map,
    get_feature,
    register_feature,
)
from crowdpilot.irl.lattice import Lattice
from crowdpilot.irl.local import Demonstration, LocalConfig, LocalIRL, LocalResult
from crowdpilot.irl.maxent import (
    DemoGroup,
    FitResult,
    MaxEntIRL,
    PassResult,
    maxent_pass,
    sample_paths,
    solve_soft,
)

__all__ = [
    "DEFAULT_FEATURES",
    "DemoGroup",
    "Demonstration",
    "FeatureDef",
    "FeatureSet",
    "FieldContext",
    "FitResult",
    "Lattice",
    "LatticeFeatures",
    "LocalConfig",
    "LocalIRL",
    "LocalResult",
    "MaxEntIRL",
    "PassResult",
    "Plan",
    "UnreachableGoalError",
    "astar",
    "clearance_map",
    "cost_to_go",
    "dijkstra",
    "get_feature",
    "maxent_pass",
    "register_feature",
    "sample_paths",
    "solve_soft",
]
