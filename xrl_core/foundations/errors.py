"""The project's exceptions.

Every error a user can cause derives from :class:`XRLError` and carries a message that names the
problem and the fix. The CLI prints ``error: <message>`` and exits non-zero; the dashboard shows it
with ``st.error``. Programming errors are left as ordinary Python exceptions.
"""

from __future__ import annotations


class XRLError(Exception):
    """Base class of every user-facing error of xrl."""


class UnknownNameError(XRLError, KeyError):
    """A name (env id, metric, estimator, ...) that no registry holds."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class AgentLoadError(XRLError):
    """A file that is not a loadable stable-baselines3 agent."""


class UntrustedAgentError(AgentLoadError):
    """An agent file that needs more than the allow-list to load, unless the user trusts it."""


class SpaceMismatchError(XRLError):
    """An agent whose observation or action space does not fit the environment."""


class UnsupportedSpaceError(XRLError):
    """An action or observation space the project does not handle."""


class DatasetError(XRLError):
    """A dataset file that is corrupt, foreign, from another env or of an unknown schema."""


class OutputPathError(XRLError):
    """An output path that cannot be written."""


class ReplayMismatchError(XRLError):
    """Restoring a recorded state did not reproduce the recorded observation."""


class NotReplayableError(XRLError):
    """An episode without a recorded reset seed, asked for something that replays it."""


class NotRenderableError(XRLError):
    """An env that gives no rgb_array frames, asked for a frame or a video."""


class TrajectoryNotFoundError(XRLError, KeyError):
    """An episode id that the dataset does not hold."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class StepOutOfRangeError(XRLError, IndexError):
    """A step index outside a trajectory."""


class InvalidParameterError(XRLError, ValueError):
    """A parameter value outside its documented limits."""


class MissingDependencyError(XRLError, ImportError):
    """An optional dependency is not installed; the message names the package."""


class ClusterError(XRLError):
    """A compute cluster (Ray) that cannot be reached or used; the message says what to check."""


class AssetNotFoundError(XRLError):
    """A bundled agent or dataset is missing; the message names the command that rebuilds it."""


class UnsupportedFormatError(XRLError, ValueError):
    """An output file format that xrl cannot write; the message lists the ones it can."""


class UnsupportedEnvError(XRLError):
    """A Gymnasium env xrl cannot derive a spec for (no time limit, cannot be made)."""


class NondeterministicEnvError(ReplayMismatchError):
    """An env whose seed + action replay does not reproduce its own observations."""
