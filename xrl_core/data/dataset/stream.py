"""Streamed reads of a dataset file: its episodes a chunk at a time, never the whole file in memory.

:class:`DatasetStream` checks the file as :func:`xrl_core.data.dataset.load_dataset` does (metadata,
env, columns) before any episode is read, then yields lists of at most ``chunk_episodes``
:class:`Trajectory` objects, decoded and checked by the same code as a whole-file read
(:func:`xrl_core.data.dataset.parquet.decode_episodes`), so a streamed episode equals the loaded one
bit for bit. Episode ids are checked unique across the whole file as the chunks go by.

Peak memory is one Parquet read batch: ``chunk_episodes`` episodes, plus the compressed column
chunk of the row group being read. Files written by :func:`save_dataset` have row groups of about
:data:`xrl_core.data.dataset.parquet.ROW_GROUP_STEPS` steps; older files hold one row group, which
streams as well (only the compressed bytes of the group are held whole).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from pyarrow import ArrowException

from xrl_core.data.dataset.checks import check_arrow_schema
from xrl_core.data.dataset.container import content_hasher, hash_trajectory
from xrl_core.data.dataset.parquet import COLUMNS, SCHEMA_VERSION, decode_episodes, read_metadata
from xrl_core.data.trajectory import Trajectory
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import DatasetError, InvalidParameterError, XRLError

DEFAULT_CHUNK_EPISODES = 256


class DatasetStream:
    """A dataset file read chunk by chunk; every pass over :meth:`chunks` reads the file again."""

    def __init__(self, path: str | os.PathLike, env_id: str | None = None,
                 chunk_episodes: int = DEFAULT_CHUNK_EPISODES) -> None:
        if not isinstance(chunk_episodes, int) or chunk_episodes < 1:
            raise InvalidParameterError(f"chunk_episodes must be a whole number of at least 1; got {chunk_episodes!r}")
        self.path = Path(path)
        self.metadata = read_metadata(self.path)
        self.env_id = self.metadata.get("env_id")
        if env_id is not None and self.env_id != env_id:
            raise DatasetError(f"{self.path} holds episodes of {self.env_id}, not {env_id}; pass a dataset for"
                               f" {env_id} or use --env {self.env_id}")
        try:
            get_env_spec(self.env_id)
        except XRLError:
            raise DatasetError(f"{self.path} is for env {self.env_id!r}, which this xrl does not support") from None
        self.chunk_episodes = chunk_episodes
        try:
            meta = pq.ParquetFile(self.path).metadata
        except (OSError, ValueError, ArrowException) as exc:
            raise DatasetError(f"{self.path} could not be read ({type(exc).__name__}); it is corrupt or truncated") from None
        schema = meta.schema.to_arrow_schema()
        missing = [c for c in COLUMNS if c not in schema.names]
        if missing:
            raise DatasetError(f"{self.path} lacks the columns {missing}; it was not written by xrl schema {SCHEMA_VERSION}")
        # Column types before any episode is read: a stream never yields chunks of a file it then refuses for its types.
        check_arrow_schema(self.path, schema, get_env_spec(self.env_id).is_continuous,
                           int(self.metadata["schema_version"]))
        self.num_episodes = int(meta.num_rows)
        self.num_row_groups = int(meta.num_row_groups)
        if self.num_episodes == 0:
            raise DatasetError(f"{self.path} holds no episodes; collect some with `xrl collect`")

    def chunks(self) -> Iterator[list[Trajectory]]:
        """The file's episodes in file order, ``chunk_episodes`` at a time (the last chunk may be shorter)."""
        seen: set[int] = set()
        try:
            # pre_buffer would keep the read-ahead byte ranges of every row group read so far: memory
            # then grows with the file (measured: ~360 MB more at 10M steps), not with the chunk.
            pf = pq.ParquetFile(self.path, page_checksum_verification=True, pre_buffer=False)
            batches = pf.iter_batches(batch_size=self.chunk_episodes)
        except (OSError, ValueError, ArrowException) as exc:
            raise DatasetError(f"{self.path} could not be read ({type(exc).__name__}); it is corrupt or truncated") from None
        while True:
            try:
                batch = next(batches)
            except StopIteration:
                return
            except (OSError, ValueError, ArrowException) as exc:
                raise DatasetError(f"{self.path} could not be read whole ({type(exc).__name__}); it is corrupt or"
                                   " truncated") from None
            if batch.num_rows == 0:
                continue
            trajs = decode_episodes(self.path, pa.Table.from_batches([batch]), self.metadata, self.env_id)
            for t in trajs:
                if t.episode_id in seen:
                    raise DatasetError(f"{self.path}: episode ids repeat; the file is corrupt")
                seen.add(t.episode_id)
            yield trajs

    def validate(self) -> None:
        """Read the whole file once, a chunk at a time, so a corrupt value is refused before any scoring starts.

        :meth:`chunks` checks each chunk's values as it decodes it; without this pass a NaN in the last
        chunk would stop a streamed ranking after the work on every chunk before it.
        """
        for _ in self.chunks():
            pass

    def content_key(self) -> str:
        """:meth:`Dataset.content_key` of the whole file, computed chunk by chunk."""
        h = content_hasher(self.env_id)
        for chunk in self.chunks():
            for t in chunk:
                hash_trajectory(h, t)
        return h.hexdigest()[:16]

    def __repr__(self) -> str:
        return (f"DatasetStream({str(self.path)!r}, env_id={self.env_id!r}, episodes={self.num_episodes},"
                f" row_groups={self.num_row_groups}, chunk_episodes={self.chunk_episodes})")
