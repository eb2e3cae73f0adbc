"""xrl: trajectory-level explanations for reinforcement-learning agents.

The core library: environments, agents, datasets, importance metrics, counterfactuals and
rendering. It never imports Streamlit; ``dashboard/`` and the ``xrl`` CLI are thin layers on it.
"""

__version__ = "0.1.0"
