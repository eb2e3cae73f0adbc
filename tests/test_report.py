"""The offline HTML report: self-contained, escaped, the same branches as explain; bad input refused first."""

from __future__ import annotations

import base64
import json
import re

import pytest

from xrl_core.cli.main import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def acrobot_files(tiny_run):
    r = tiny_run("Acrobot-v1")
    return ["--env", "Acrobot-v1", "--agent", str(r.agent_path), "--dataset", str(r.training_dataset)]


def test_report_is_one_self_contained_file_with_the_explained_branches(acrobot_files, tmp_path, capsys):
    out = tmp_path / "r.html"
    code, _, err = run(capsys, "report", *acrobot_files, "--out", str(out))
    assert code == 0, err
    text = out.read_text()
    # Nothing is fetched: no external URL is referenced by src, href or CSS.
    assert not re.search(r"""(src|href)\s*=\s*['"]?(https?:|//)""", text)
    assert "url(http" not in text and "@import" not in text
    m = re.search(r"src='data:video/mp4;base64,([A-Za-z0-9+/=]+)'", text)
    assert m and base64.b64decode(m.group(1))[4:8] == b"ftyp"  # an MP4 inside
    assert text.count("<svg") >= 2 and "autoplay muted loop" in text
    # The same verdict as explain for the same episode and step.
    ep, step = re.search(r"episode (\d+), step (\d+)", text).groups()
    code, js, _ = run(capsys, "explain", *acrobot_files, "--trajectory", ep, "--branch-steps", step, "--json")
    verdict = json.loads(js)["verdict"]
    assert verdict.replace("'", "&#x27;") in text
    assert f"--trajectory {ep} --branch-steps {step}" in text  # how to reproduce it


def test_report_escapes_what_comes_from_data():
    from xrl_core.counterfactuals.records import CounterfactualResult
    from xrl_core.explain.report_html import ReportContent, report_html

    result = CounterfactualResult("Acrobot-v1", 1, 2, {"return": -5.0, "length": 5, "outcome": "goal reached"}, [],
                                  {"total": 0, "worse": 0, "equal": 0, "better": 0}, "<script>alert(1)</script>", {},
                                  [0])
    content = ReportContent("Acrobot-v1", "v_goal", "<img src=x onerror=alert(1)>", 1, 5, [], [], 1, 0,
                            [{"step": 0, "action": "<b>", "importance": 1.0, "delta_q": 1.0, "radical": 1.0,
                              "reward": -1.0}], [0], result, None, ["xrl rank --env '<x>'"])
    text = report_html(content)
    assert "<script>alert" not in text and "<img src=x" not in text and "&lt;script&gt;" in text


@pytest.mark.parametrize("extra, message", [
    (["--out", "r.txt"], "one .html file"),
    (["--out", "dir/"], "one .html file"),
    (["--out", "r.html", "--step", "3"], "--step needs --trajectory"),
    (["--out", "r.html", "--trajectory", "0", "--step", "99999"], "outside episode"),
    (["--out", "r.html", "--trajectory", "123456"], "not in this dataset"),
    (["--out", "r.html", "--metric", "vgoal"], "Did you mean"),
    (["--out", "r.html", "--top", "0"], "--top must be at least 1"),
    # As rank and explain refuse it (report applied --param over the text silently).
    (["--out", "r.html", "--metric", "v_goal:eps=0.1", "--param", "eps=0.2"], "set each parameter in one place"),
    (["--out", "r.html", "--q-estimator", "native"], "'native' Q-estimator"),
    (["--out", "r.html", "--q-param", "bin=3"], "has no parameter 'bin'"),
])
def test_report_bad_input_fails_in_one_line_before_any_work(acrobot_files, tmp_path, capsys, monkeypatch, extra,
                                                            message):
    from xrl_core.metrics import Scorer

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(Scorer, "score_dataset", lambda *a, **k: pytest.fail("scored before the input was checked"))
    code, _, err = run(capsys, "report", *acrobot_files, *extra)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not list(tmp_path.glob("*.html"))


@pytest.mark.browser
@pytest.mark.slow
def test_report_opens_offline_in_chromium_and_its_video_plays(acrobot_files, tmp_path, capsys):
    """The report in Debian's Chromium with the network cut: every byte is inside, the video plays."""
    import os
    from pathlib import Path

    if not Path("/usr/bin/chromium").exists():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("/usr/bin/chromium is missing; install it with apt-get install chromium")
        pytest.skip("/usr/bin/chromium is missing")
    sync_api = pytest.importorskip("playwright.sync_api")
    out = tmp_path / "report.html"
    assert run(capsys, "report", *acrobot_files, "--out", str(out))[0] == 0
    args = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--host-resolver-rules=MAP * ~NOTFOUND",
            "--autoplay-policy=no-user-gesture-required"]
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path="/usr/bin/chromium",
                                                       headless=True, args=args, offline=True)
        try:
            page = browser.new_page()
            requests = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto(out.as_uri())
            page.wait_for_function("document.querySelector('video').currentTime > 0.5", timeout=60_000)
            assert page.evaluate("document.querySelector('video').paused") is False
            assert page.evaluate("document.querySelectorAll('svg').length") >= 2
            assert all(u.startswith(("file:", "data:")) for u in requests), requests
        finally:
            browser.close()


def test_the_cli_and_the_dashboard_path_make_the_same_video_file(acrobot_files, tmp_path, capsys, tiny_run):
    """`xrl render` and the dashboard (pipeline.explain, then render.counterfactual_video) give the
    same bytes for the same selection: one title, one set of labels, one cache key."""
    from xrl_core.agents.agent import load_agent
    from xrl_core.counterfactuals.records import CounterfactualConfig
    from xrl_core.data.dataset import load_dataset
    from xrl_core.metrics import Scorer
    from xrl_core.explain.pipeline import explain
    from xrl_core.counterfactuals.policies import resolve_policy_source
    from xrl_core.render import counterfactual_video

    r = tiny_run("Acrobot-v1")
    ds = load_dataset(r.training_dataset)
    traj = ds.trajectories[0]
    out = tmp_path / "cli.mp4"
    code, _, err = run(capsys, "render", *acrobot_files, "--trajectory", str(traj.episode_id), "--step", "2",
                       "--out", str(out), "--quiet")
    assert code == 0, err
    agent = load_agent(r.agent_path, "Acrobot-v1")
    ex = explain(Scorer(agent, ds, "tabular"), "v_goal", episode_id=traj.episode_id,
                 config=CounterfactualConfig(branch_steps=(2,)), policy=resolve_policy_source(agent, ds))
    assert counterfactual_video(ex.result, traj, 2).read_bytes() == out.read_bytes()


def test_report_warns_when_the_q_estimator_sees_one_action_at_most_steps(tmp_path, capsys):
    """The bundled frozen Acrobot data under tabular Q: dQ = 0 at 88% of its steps; the report says
    so beside its ranking, as `xrl rank` does."""
    from xrl_core.data.assets import bundled

    out = tmp_path / "r.html"
    code, _, err = run(capsys, "report", "--env", "Acrobot-v1", "--dataset", str(bundled("Acrobot-v1").dataset("frozen")),
                       "--out", str(out))
    assert code == 0, err
    assert "dQ is 0 at 88% of the 7,833 steps" in out.read_text()


def test_report_ranks_with_the_options_given_and_its_commands_carry_them(acrobot_files, tmp_path, capsys):
    # `--aggregate` was accepted and ignored (the report ranked by the mean), and the "Reproduce it" commands
    # dropped --q-estimator/--q-param/--aggregate/--top, so they printed another ranking than the report's.
    import html
    import shlex

    options = ["--aggregate", "max", "--q-param", "bins=4"]
    out = tmp_path / "r.html"
    code, _, err = run(capsys, "report", *acrobot_files, *options, "--top", "3", "--out", str(out))
    assert code == 0, err
    text = html.unescape(out.read_text())
    episode = int(re.search(r"episode (\d+), step (\d+)", text).group(1))
    code, js, _ = run(capsys, "rank", *acrobot_files, *options, "--pick-from", "3", "--json")
    assert json.loads(js)["selected"]["episode_id"] == episode
    assert "ranked by their max importance" in text
    # The report's own rank command gives that pick again.
    line = re.findall(r"xrl rank [^<\n]*", text)[0]
    argv = shlex.split(line)[1:]
    assert "--aggregate" in argv and "bins=4" in argv and argv[argv.index("--pick-from") + 1] == "3"
    code, js, err = run(capsys, *argv, "--json")
    assert code == 0 and json.loads(js)["selected"]["episode_id"] == episode, err


def test_reproduce_commands_keep_where_the_agent_and_data_came_from():
    from xrl_core.explain.report_html import reproduce_commands

    cmds = reproduce_commands("my/Env-v0", "v_goal", 3, 7, "episode", "a.zip", None, "r.html",
                              source_options=["--env-module", "my_pkg", "--dataset-kind", "frozen"],
                              checkpoints="ck.npz")
    assert all("--env-module my_pkg --dataset-kind frozen" in c for c in cmds)
    assert all("--policy episode --checkpoints ck.npz" in c for c in cmds[1:])
    assert "--top 5" in cmds[0] and "--pick-from" not in cmds[0]


def test_the_commands_of_a_report_on_the_bundled_frozen_data_name_that_data(tmp_path, capsys):
    # They named no dataset, so `xrl rank` ran on the bundled training data instead.
    out = tmp_path / "r.html"
    code, _, err = run(capsys, "report", "--env", "Acrobot-v1", "--dataset-kind", "frozen", "--out", str(out))
    assert code == 0, err
    assert "xrl rank --env Acrobot-v1 --dataset-kind frozen --metric v_goal --top 5" in out.read_text()
    assert "rendering" in err and "frame" in err  # the video's progress, after the branches' (it showed none)
