"""The counterfactual engines: branch specs of recorded episodes in, branch rollouts out.

A :class:`BranchSpec` restores the exact state at ``step`` of a trajectory (checked against the
recording), forces its actions, then lets the policy play to the episode's end or its ``stop`` step.
The engine is chosen once per job (:func:`plan_engine`); both step through :func:`lockstep`:

- ``inline`` (:mod:`.inline`): each branch restores its state through the env's exact-state route
  (prefix replay, or a direct route such as Acrobot's), in chunks run by an executor
  (:mod:`xrl_core.engines.executors`: local worker processes, or Ray tasks).
- ``tree`` (:mod:`.tree`, :mod:`.walker`): for envs restored by replay, a walker follows the episode
  once and forks exact env copies, which act with the certified numpy copy of the policy
  (:mod:`.numpy_policy`) and ask this process for the rows it cannot certify.

Results do not depend on the engine, the batch or the worker count (padded batches, one noise
generator per branch, uncertain rows answered as the inline engine computes them).

The package's own file imports nothing: the walker processes import what they need of it, not the
whole wing. The entry points are in :mod:`.jobs` (``run_branches``, ``run_branch_jobs``, ``plan_engine``).
"""
