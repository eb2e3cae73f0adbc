"""Where :mod:`xrl_core.params` (parameters declared as data) lived before it moved down to the foundations.

Kept so that plugins written against ``xrl_core.metrics.params`` still load; new code imports ``xrl_core.params``.
"""

from xrl_core.params import KINDS, ParamSpec, check_ordered, parse_assignments, resolve_params  # noqa: F401
