"""One path in: what the CLI and the dashboard both call (explain, report, fidelity, drift,
agreement, the demo) and what a page shows (records, choices, stored rankings, sentences,
exports, uploads, charts).
"""
