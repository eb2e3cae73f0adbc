"""The words of the method in one place: the tooltips (``help=``) of every page say the same thing."""

from __future__ import annotations

DELTA_Q = ("ΔQ(s): how much the choice matters at state s, the agent's best action value minus its worst"
           " (max_a Q(s,a) - min_a Q(s,a)).")
R = ("R(s,a), the radical term: the weight the chosen metric puts on the step (v_goal: the agent's value of s"
     " relative to the value where the episode ended).")
I = "I(s,a) = ΔQ(s) × R(s,a): the importance of one step. The critical states are the steps where it is highest."
I_TAU = ("I_tau: the importance of a whole trajectory, the mean of I(s,a) over its steps. Trajectories are ranked"
         " by it, most important first.")
REGRET = ("Regret: the null branch's return (the agent's own action played on the same way; its mean where sampled)"
          " minus the mean return of the alternatives forced at that step. Positive: the agent's own choice did"
          " better than the alternatives on average; negative: they did better.")
NULL_BRANCH = ("The null branch: the agent's own action at the branch step (held as long as the alternatives are),"
               " then the same policy playing on. Alternatives are compared with it, not with the recorded episode: a"
               " sampled episode played on by the policy's mode already differs from its record. Sampled: worse or"
               " better only where the 95% interval of the mean return difference excludes 0; one rollout each:"
               " within the near-tie tolerance counts as the same.")
METRIC = "State importance I(s,a) = ΔQ(s) × R(s,a); the trajectory's importance I_tau is its mean. " + R
