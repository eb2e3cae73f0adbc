"""docs/RESULTS.md's seed tables: a run without --runs keeps them, marked as kept, instead of dropping them."""

from __future__ import annotations

from xrl_core.explain.report import KEPT_SEEDS_NOTE, SEEDS_HEADING, results_markdown, write_results


def test_a_run_without_runs_keeps_the_seed_tables_marked_as_kept(tmp_path):
    page = tmp_path / "RESULTS.md"
    page.write_text("# Results\n\n## Reading\n\n<!-- reading:start -->\nx\n<!-- reading:end -->\n\n"
                    f"{SEEDS_HEADING}\n\nThe same tables for every training seed.\n\n| a | b |\n|---|---|\n| 1 | 2 |\n")
    write_results([], page, "xrl reproduce")
    text = page.read_text()
    assert f"{SEEDS_HEADING}\n\n{KEPT_SEEDS_NOTE}\n\nThe same tables for every training seed." in text
    assert "| 1 | 2 |" in text
    write_results([], page, "xrl reproduce")  # again: the note is not repeated
    assert page.read_text().count("Kept from an earlier run") == 1
    # a page that never had them gets none
    assert SEEDS_HEADING not in results_markdown([], "xrl reproduce", None)
