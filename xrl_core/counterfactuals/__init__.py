"""Counterfactual analysis: the branch configuration, records, summaries and verdicts, who plays
the branches (the policy that acted), and what a heavy job will cost before it starts.
"""
