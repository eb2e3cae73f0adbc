"""Trajectory datasets: one Parquet file per dataset, one row per episode.

Split by concern, as Minari splits its dataset code: :mod:`.container` (the :class:`Dataset`
object), :mod:`.parquet` (the file codec: :func:`save_dataset`, :func:`load_dataset`) and
:mod:`.checks` (what values an env allows). The names below are the package's API.

Schema (version 2; version 3 when some seed is unknown), one row per episode:

=========================  ==========================  ===========================================
column                     Arrow type                  meaning
=========================  ==========================  ===========================================
episode_id                 int64                       unique within the file
seed                       int64                       the seed ``env.reset(seed=...)`` was given;
                                                       (v3) null when not recorded (an imported episode:
                                                       it ranks, but cannot be replayed)
observations               list<list<float32>>         o_0..o_T, T+1 rows of obs_dim
actions                    list<int64> or              a_0..a_{T-1} as the env took them
                           list<list<float32>>         (continuous: the clipped action vector)
rewards                    list<float64>               r_0..r_{T-1}
terminated, truncated      bool                        how the episode ended
return                     float64                     sum of rewards
length                     int64                       T
collected_at_timestep      int64                       training timestep at the episode's start,
                                                       -1 for the frozen (final) policy
policy                     string                      "stochastic" (sampled, e.g. training
                                                       rollouts) or "deterministic"; optional
                                                       on read ("unknown" when absent)
checkpoint_ids             list<int64>                 (v2) the training checkpoints that played
                                                       the episode; empty when none is known
checkpoint_starts          list<int64>                 (v2) the step from which each of them acted
=========================  ==========================  ===========================================

Files are written in row groups of about 65,536 observation rows (``parquet.ROW_GROUP_STEPS``), so
:mod:`.stream` can read a file a chunk of episodes at a time; the groups change nothing for a reader.

Version 2 added the checkpoint columns and the ``checkpoints`` metadata entry
(``{"file": "checkpoints.npz", "run_id": ...}``, see :mod:`xrl_core.agents.checkpoints`); version 1
files still load, with no checkpoints. Version 3 lets the seed be null; a file is written as version 3
only when some episode has no seed, so every file with all its seeds stays readable by version-2 readers.

File metadata under the key ``xrl`` (JSON): ``schema_version``, ``env_id``, ``kind``
("training", "frozen" or "collected"), ``obs_dim``, ``action_kind``, ``action_dim``,
``gymnasium_version``, ``sb3_version``, ``xrl_version``, ``agent_sha256``, ``checkpoints`` and free ``extra``.
"""

from xrl_core.data.dataset.checks import (
    SpaceFacts,
    check_values,
    env_space_facts,
    get_env_obs_dim,
)
from xrl_core.data.dataset.container import Dataset, library_versions
from xrl_core.data.dataset.parquet import (
    COLUMNS,
    METADATA_KEY,
    SCHEMA_VERSION,
    EpisodeFacts,
    load_dataset,
    read_episode_facts,
    read_metadata,
    save_dataset,
)

__all__ = ["COLUMNS", "METADATA_KEY", "SCHEMA_VERSION", "Dataset", "EpisodeFacts", "SpaceFacts", "check_values",
           "env_space_facts", "get_env_obs_dim", "library_versions", "load_dataset", "read_episode_facts",
           "read_metadata", "save_dataset"]
