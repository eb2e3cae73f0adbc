"""One trajectory: previous/next step (buttons with the arrow keys as shortcuts) and the episode's video
started at the chosen step."""

from __future__ import annotations

import pytest

pytest.importorskip("streamlit")

from tests.test_dashboard import app, goto, lander_assets, ok, text  # noqa: E402,F401  (fixtures)


def test_previous_and_next_step_move_the_shared_step_within_the_episode(lander_assets):
    at = ok(goto(ok(app().run()), "trajectory"))
    at.slider(key="traj_step").set_value(3).run()
    at.button(key="traj_next").click().run()
    assert ok(at).slider(key="traj_step").value == 4
    at.button(key="traj_prev").click().run()
    at.button(key="traj_prev").click().run()
    assert ok(at).slider(key="traj_step").value == 2
    at.slider(key="traj_step").set_value(0).run()
    assert at.button(key="traj_prev").disabled and not at.button(key="traj_next").disabled
    last = at.slider(key="traj_step").max
    at.slider(key="traj_step").set_value(last).run()
    assert at.button(key="traj_next").disabled
    # The step is the shared one: Counterfactuals opens at it (the last step branches from the one before).
    at.slider(key="traj_step").set_value(5).run()
    at = ok(goto(at, "counterfactuals"))
    assert at.session_state["cf_step"] == 5 or at.session_state["cf_critical"] == 5


def test_the_episode_video_starts_at_the_chosen_step(lander_assets):
    from xrl_core.render import episode_video

    at = ok(goto(ok(app().run()), "trajectory"))
    at.slider(key="traj_step").set_value(7).run()
    at.toggle(key="traj_watch").set_value(True).run()
    ok(at)
    videos = at.get("video")
    assert len(videos) == 1
    assert "From step 7 (0.2 s into the episode's video)" in text(at)  # 7 / 30 fps
    assert videos[0].proto.start_time == 0  # Streamlit's whole seconds; the page's script seeks to 0.2333
    at.slider(key="traj_step").set_value(45).run()
    assert ok(at).get("video")[0].proto.start_time == 1 and "From step 45 (1.5 s" in text(at)


def test_episode_video_seconds_follow_the_steps(tiny_run):
    """Known answer: one panel in real time, no lead-in, no hold: step t first shows at t / fps."""
    from xrl_core.data.dataset import load_dataset
    from xrl_core.render import episode_video
    from xrl_core.render.plan import DEFAULT_FPS

    run = tiny_run("LunarLander-v3")
    traj = load_dataset(run.out_dir / "training.parquet", env_id="LunarLander-v3").trajectories[0]
    path, seconds = episode_video("LunarLander-v3", traj)
    assert path.exists() and path.stat().st_size > 0
    assert len(seconds) == traj.length + 1
    assert seconds == pytest.approx([t / DEFAULT_FPS for t in range(traj.length + 1)])
