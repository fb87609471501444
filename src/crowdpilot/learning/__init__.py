"""Learning algorithms: tabular Q-learning (and, in later modules, deep RL and safe RL)."""
