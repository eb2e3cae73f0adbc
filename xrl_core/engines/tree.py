"""The tree engine: the walker's exact env copies play the branches (:mod:`xrl_core.engines.walker`);
this process starts the walker, answers its copies' questions with torch, and collects. Prefix replay,
O(T^2) env steps to branch every step of a T-step episode, becomes O(T)."""

from __future__ import annotations

import os
import selectors
import subprocess
import sys
from collections.abc import Sequence

import numpy as np

from xrl_core.data.trajectory import Trajectory
from xrl_core.engines.lockstep import BATCH, act_rows
from xrl_core.engines.numpy_policy import greedy_net
from xrl_core.engines.spec import BranchRollout, BranchSpec, noise_seed
from xrl_core.engines.walker import ActionSet, read_message, write_message
from xrl_core.foundations.errors import ReplayMismatchError
from xrl_core.foundations.progress import ProgressFn

# The groups: about this many branches per forked copy, from steps at most this far apart (a copy's
# policy call costs about the same for 10 rows as for 20). Larger where every action is asked (one
# padded torch batch a group a tick). Measured: docs/COUNTERFACTUALS.md, *Measured*.
TREE_GROUP = 24
TREE_SPAN = 12
TREE_ASK_GROUP = 192
TREE_ASK_SPAN = 24
ANSWER_TIMEOUT_S = 120.0
RERUN = "rerun with the inline engine to see why (xrl explain --engine inline; engine='inline' in Python)"


def tree_groups(items: Sequence[tuple[int, BranchSpec]], group: int = TREE_GROUP,
                span: int = TREE_SPAN) -> list[list[tuple[int, BranchSpec]]]:
    """Cut ``(index, spec)`` items, by step, into groups (each played by one forked copy).

    Consecutive runs of the items sorted by step: row ``i`` of a group is never at an earlier step than
    row ``i`` of the group before, which lets the walker's env ``i`` only step forward."""
    groups: list[list] = []
    for item in sorted(items, key=lambda it: (it[1].step, it[0])):
        g = groups[-1] if groups else None
        if g is None or len(g) >= group or item[1].step - g[0][1].step > span:
            groups.append([item])
        else:
            g.append(item)
    return groups


def tree_shape(spec_env) -> tuple[int, int]:
    """The ``(group, span)`` for an env: larger groups where every action is asked."""
    return (TREE_ASK_GROUP, TREE_ASK_SPAN) if spec_env.is_continuous else (TREE_GROUP, TREE_SPAN)


def tree_replay_steps(items: Sequence[tuple[int, BranchSpec]], shape: tuple[int, int] = (TREE_GROUP, TREE_SPAN)) -> int:
    """The env steps the walker spends following the episode: its env ``i`` goes to the step of row
    ``i`` of each group in turn (rows keep their places: each env steps forward only)."""
    reach: dict[int, int] = {}
    for g in tree_groups(items, *shape):
        for i, (_, spec) in enumerate(g):
            reach[i] = spec.step
    return sum(reach.values())


def tree_nets(agent, specs: Sequence[BranchSpec], policies) -> tuple[list, list[int]] | None:
    """``(nets, net_of)``: the numpy copies of the policies that would play ``specs`` (None each for
    continuous actions: every row is asked), and each spec's index into them; None where a discrete
    policy cannot be copied (then the tree engine cannot play them). Built once per job, when the
    engine is chosen."""
    nets, net_of, seen = [], [], {}
    for spec in specs:
        p = policies.for_step(spec.step)
        if id(p) not in seen:
            net = None if agent.spec.is_continuous else greedy_net(p)
            if net is None and not agent.spec.is_continuous:
                return None
            seen[id(p)] = len(nets)
            nets.append(net)
        net_of.append(seen[id(p)])
    return nets, net_of


def run_tree(agent, traj: Trajectory, items: Sequence[tuple[int, BranchSpec]], policies, stochastic: bool,
             seed: int, nets: tuple[list, list[int]], progress: ProgressFn | None = None,
             slots: int = 1) -> list[tuple[int, BranchRollout]]:
    """Play ``(index, spec)`` items with ``nets`` (:func:`tree_nets` of every spec of the job, by index)."""
    spec_env = agent.spec
    copies, net_of = nets
    acting: dict[int, object] = {}
    for index, spec in items:
        acting.setdefault(net_of[index], policies.for_step(spec.step))
    groups = [[(index, spec, net_of[index], noise_seed(seed, spec) if stochastic else None) for index, spec in g]
              for g in tree_groups(items, *tree_shape(spec_env))]

    def answer(net: int, obs: np.ndarray, noise: np.ndarray | None) -> list:
        # As the inline engine computes them, in padded batches of BATCH rows (a row's actions do not
        # depend on the other rows of a padded batch), with the rows' own noise when sampled.
        return [a for start in range(0, len(obs), BATCH)
                for a in act_rows(acting[net], obs[start:start + BATCH],
                                  None if noise is None else noise[start:start + BATCH], BATCH, spec_env.is_continuous)]

    prefix = np.asarray(traj.actions)
    actions = ActionSet(spec_env.is_continuous, np.asarray(spec_env.action_grid) if spec_env.is_continuous else None,
                        tuple(spec_env.env_action(k) for k in range(spec_env.n_actions)))
    setup = {"env_id": spec_env.id, "seed": int(traj.seed), "observations": traj.observations, "groups": groups,
             "prefix": list(prefix) if prefix.ndim > 1 else prefix.tolist(), "actions": actions,
             "nets": copies, "stochastic": stochastic}
    walker = Walker(max(1, slots), setup, f"episode {traj.episode_id} of {spec_env.id}")
    try:
        return walker.run(answer, sum(map(len, groups)), progress)
    finally:
        walker.close()


def mismatch_message(what: str, step: int) -> str:
    return (f"replay of {what} gave a different observation than recorded at step {step}; the dataset was"
            " recorded with another env version or its actions were not the ones the env took (see docs: exact"
            " replay)")


def _close_fds(fds) -> None:
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass


class Walker:
    """This process's side of a walker subprocess: ``slots`` pairs of slot pipes (``go``: to a copy,
    ``done``: from it), a command pipe and a reply pipe. Sends ``setup`` (its groups must be
    consecutive runs of the branches sorted by step), answers the copies' questions, collects."""

    def __init__(self, slots: int, setup: dict, what: str) -> None:
        steps = [row[1].step for g in setup["groups"] for row in g]
        if steps != sorted(steps):  # the walker's envs only step forward
            raise RuntimeError(f"the tree engine's groups are out of step order (an internal error); {RERUN}")
        self.what, self.proc = what, None
        pipes = [(os.pipe(), os.pipe()) for _ in range(slots)]
        self.go, self.done = [g[1] for g, _ in pipes], [d[0] for _, d in pipes]
        theirs = [g[0] for g, _ in pipes] + [d[1] for _, d in pipes]
        cmd_r, self.cmd_w = os.pipe()
        self.reply_r, reply_w = os.pipe()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "xrl_core.engines", str(cmd_r), str(reply_w)],
                pass_fds=[cmd_r, reply_w, *theirs], env={**os.environ, "PYTHONUNBUFFERED": "1"}, close_fds=True)
            write_message(self.cmd_w, {**setup, "go": theirs[:slots], "done": theirs[slots:]})
        except BaseException:
            self.close()
            raise
        finally:
            _close_fds([cmd_r, reply_w, *theirs])

    def run(self, answer, total: int, progress: ProgressFn | None = None) -> list[tuple[int, BranchRollout]]:
        """Every branch's ``(index, rollout)``; ``answer(net, obs, noise)``: torch's actions for a question."""
        out: list = []
        finished = False
        watch = {fd: slot for slot, fd in enumerate(self.done)}
        sel = selectors.DefaultSelector()  # not select(): a long-lived process may hold fds above 1024
        for fd in [*watch, self.reply_r]:
            sel.register(fd, selectors.EVENT_READ)
        try:
            while not (finished and len(out) == total):
                ready = [key.fd for key, _ in sel.select(ANSWER_TIMEOUT_S)]
                if not ready:
                    raise RuntimeError(f"the tree engine's walker stopped answering; {RERUN}")
                before, asks = len(out), []
                for fd in ready:
                    msg = read_message(fd)
                    if fd == self.reply_r:
                        kind = "died unexpectedly" if msg is None else msg[0]
                        if kind == "mismatch":
                            raise ReplayMismatchError(mismatch_message(self.what, int(msg[1])))
                        if kind != "finished":
                            raise RuntimeError(f"the tree engine's walker {kind}: {msg and msg[1]}; {RERUN}")
                        finished = True
                        sel.unregister(fd)
                    elif msg is None:  # the walker and every copy have exited
                        del watch[fd]
                        sel.unregister(fd)
                    elif msg[0] == "ask":
                        asks.append((watch[fd], *msg[1:]))
                    elif msg[0] == "done":
                        out.extend(msg[1])
                    else:
                        raise RuntimeError(f"the env raised an error while a branch was played: {msg[1]}")
                self._answer(asks, answer)
                if progress and len(out) > before:
                    progress(len(out), total)
                if finished and len(out) < total and not watch:
                    raise RuntimeError(f"the tree engine lost {total - len(out)} branches; {RERUN}")
        finally:
            sel.close()
        return out

    def _answer(self, asks: list, answer) -> None:
        """Answer the questions ``(slot, net, obs, noise)`` that arrived together: one call per policy
        for all their rows (a row's actions do not depend on the other rows of a padded batch)."""
        by_net: dict = {}
        for ask in asks:
            by_net.setdefault(ask[1], []).append(ask)
        for net, group in by_net.items():
            noise = None if group[0][3] is None else np.concatenate([a[3] for a in group])
            actions, start = answer(net, np.concatenate([a[2] for a in group]), noise), 0
            for slot, _, obs, _ in group:
                write_message(self.go[slot], actions[start:start + len(obs)])
                start += len(obs)

    def close(self) -> None:
        """Close every pipe (the walker and its copies read end-of-file and exit) and wait for the walker.
        Once only: a second call must not close fd numbers another file may hold by then."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        _close_fds([*self.go, *self.done, self.cmd_w, self.reply_r])
        if self.proc is not None:
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
