"""The one progress callback type: long work reports ``(done, total)``; front-ends draw it.

The CLI turns it into a tqdm bar on stderr (``cli.common.progress_bar``), the dashboard into
``st.progress``; the core only calls it.
"""

from __future__ import annotations

from collections.abc import Callable

ProgressFn = Callable[[int, int], None]  # (done, total); total 0 when not known yet
