"""Rendering: replayed frames, the grid video's geometry and pixels, encoders, stills, the CLI.

Short Acrobot paths built from fixed action sequences keep most tests fast; one LunarLander path
checks the outcome badge and the particle bookkeeping.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from xrl_core.envs.spec import ENVS, get_env_spec, make_env
from xrl_core.foundations.errors import (
    InvalidParameterError,
    MissingDependencyError,
    ReplayMismatchError,
    StepOutOfRangeError,
    UnsupportedFormatError,
)
from xrl_core.render import (
    RenderPath,
    compose_grid_video,
    filmstrip,
    frame_png,
    grid_frame,
    iter_grid_frames,
    plan_grid_video,
    render_frame,
    render_frames,
    scale_frame,
)
from xrl_core.render import frames as frames_mod
from xrl_core.render import layout as L

ACRO = "Acrobot-v1"
LANDER = "LunarLander-v3"


def make_path(env_id: str, seed: int, actions, label: str, branch_step: int | None = None) -> RenderPath:
    """Step ``actions`` from ``seed`` (stopping where the env ends) and record what happened."""
    env = make_env(env_id)
    env.reset(seed=seed)
    taken, rewards, terminated, truncated = [], [], False, False
    for a in actions:
        _, r, terminated, truncated, _ = env.step(a)
        taken.append(a)
        rewards.append(float(r))
        if terminated or truncated:
            break
    env.close()
    return RenderPath(label, seed, np.asarray(taken), np.asarray(rewards), terminated, truncated, branch_step)


def acrobot_paths(split: int = 5, lengths=(20, 30, 14)) -> list[RenderPath]:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 3, size=max(lengths))
    paths = [make_path(ACRO, 7, base[: lengths[0]], "original")]
    for i, n in enumerate(lengths[1:]):
        acts = base[:n].copy()
        acts[split] = (base[split] + 1 + i) % 3
        paths.append(make_path(ACRO, 7, acts, get_env_spec(ACRO).action_names[acts[split]], split))
    return paths


def env_frames(env_id: str, path: RenderPath) -> list[np.ndarray]:
    """The public route: an rgb_array env rendered at every step."""
    env = make_env(env_id, render_mode="rgb_array")
    env.reset(seed=path.seed)
    out = [env.render()]
    for a in path.actions:
        env.step(a)
        out.append(env.render())
    env.close()
    return out


# -- frames -----------------------------------------------------------------------------------------

def test_frames_count_shape_and_determinism():
    path = acrobot_paths()[0]
    a = render_frames(ACRO, path)
    b = render_frames(ACRO, path)
    assert len(a) == path.length + 1
    assert a[0].shape == (500, 500, 3) and a[0].dtype == np.uint8
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert len(render_frames(ACRO, path, start=3, stop=11, every=2)) == 4


@pytest.mark.parametrize("env_id", ENVS.names())
def test_fast_scaled_grab_equals_public_render(env_id):
    spec = get_env_spec(env_id)
    actions = [spec.env_action(k % spec.n_actions) for k in range(25)]
    path = make_path(env_id, 3, actions, "p")
    public = env_frames(env_id, path)
    assert all(np.array_equal(f, p) for f, p in zip(render_frames(env_id, path), public))
    scaled = render_frames(env_id, path, scale=0.5)
    assert all(np.array_equal(f, scale_frame(p, 0.5)) for f, p in zip(scaled, public))


def test_lander_frames_from_a_later_step_keep_particles_right(monkeypatch):
    path = make_path(LANDER, 1, [2] * 40, "main engine")  # exhaust particles on every step
    full = render_frames(LANDER, path)
    assert all(np.array_equal(x, y) for x, y in zip(render_frames(LANDER, path, start=25), full[25:]))
    assert all(np.array_equal(x, y) for x, y in zip(render_frames(LANDER, path, start=2, every=9), full[2::9]))
    # Without aging the skipped steps' particles, the frames would differ: the check above bites.
    monkeypatch.setitem(frames_mod.SKIP_FRAME_HOOKS, "fade_particles", lambda env: None)
    assert not np.array_equal(render_frame(LANDER, path, 30), full[30])


def test_replay_is_checked_against_the_path():
    path = acrobot_paths()[0]
    bad = RenderPath("bad", path.seed, path.actions, path.rewards + 1.0, path.terminated, path.truncated)
    with pytest.raises(ReplayMismatchError, match="reward at step 0"):
        render_frames(ACRO, bad)


def test_steps_outside_the_path_are_clear_errors(tmp_path):
    path = acrobot_paths()[0]
    with pytest.raises(StepOutOfRangeError, match="steps 0..20"):
        render_frames(ACRO, path, start=21)
    with pytest.raises(StepOutOfRangeError):
        frame_png(ACRO, path, -1, tmp_path / "f.png")
    with pytest.raises(StepOutOfRangeError):
        plan_grid_video(ACRO, acrobot_paths(), 20)  # the original has no action at its final state


# -- grid frames ------------------------------------------------------------------------------------

def test_plan_timeline_and_size():
    paths = acrobot_paths(split=5, lengths=(20, 30, 14))
    plan = plan_grid_video(ACRO, paths, 5, fps=10, lead_in=3, hold_split_s=0.5, hold_end_s=1.0)
    steps = list(range(2, 31))  # 3 steps of lead-in, then up to the longest path's final state
    assert plan.n_frames == len(steps) + 5 + 10
    assert plan.timeline[0] == 2 and plan.timeline[-1] == 30
    assert sorted(plan.split_frames) == list(range(3, 9))  # the split frame and its 5 holds
    h, w = plan.frame_size
    assert h % 16 == 0 and w % 16 == 0
    assert plan.layout.columns == 3 and plan.layout.content_w == 250


def test_the_branch_point_holds_long_enough_to_see_and_the_footer_stays_clear():
    paths = acrobot_paths(split=5, lengths=(20, 30, 14))
    plan = plan_grid_video(ACRO, paths, 5, fps=10, lead_in=3)  # the default hold
    assert len(plan.split_frames) >= 1.5 * plan.fps
    frames = list(iter_grid_frames(plan, workers=1))
    lay = plan.layout
    bottom = max(lay.panel(i).y + lay.panel(i).h for i in range(len(paths)))
    assert plan.frame_size[0] - bottom >= L.FOOTER_H  # room for the player's controls under every counter
    for frame in (frames[0], frames[min(plan.split_frames)], frames[-1]):
        assert (frame[bottom + 1:] == np.array(L.BACKGROUND, np.uint8)).all()


def test_webvtt_subtitles_follow_the_timeline():
    from xrl_core.render.captions import webvtt

    paths = acrobot_paths(split=5, lengths=(20, 30, 14))
    plan = plan_grid_video(ACRO, paths, 5, fps=10, lead_in=3)
    vtt = webvtt(plan, lambda s: f"step {s}")
    cues = [c.split("\n") for c in vtt.strip().split("\n\n")[1:]]
    assert vtt.startswith("WEBVTT") and len(cues) == len(set(plan.timeline))  # a held step is one cue
    assert cues[0] == ["00:00:00.000 --> 00:00:00.100", "step 2"]
    split_cue = next(c for c in cues if c[1].startswith("branch point"))
    start, end = split_cue[0].split(" --> ")
    assert split_cue[1] == "branch point · step 5" and end > start
    assert cues[-1][0].endswith(" --> 00:00:05.400")  # the end, held: n_frames / fps


def test_grid_pixels_labels_borders_badges():
    paths = acrobot_paths(split=5, lengths=(20, 30, 14))
    plan = plan_grid_video(ACRO, paths, 5, fps=10, lead_in=3)
    frames = list(iter_grid_frames(plan, workers=1))
    lay = plan.layout
    assert len(frames) == plan.n_frames and frames[0].shape == (*plan.frame_size, 3)
    raw = [render_frames(ACRO, p, scale=plan.panel_scale) for p in paths]
    split_k = min(plan.split_frames)
    after_k = max(plan.split_frames) + 1
    for i in range(3):
        label = lay.label(i)
        # The right end of the label strip has no text: pure panel colour.
        assert tuple(frames[0][label.y + 2, label.x + label.w - 3]) == L.panel_color(i)
        panel = lay.panel(i)
        assert tuple(frames[split_k][panel.y + 1, panel.x + 1]) == L.ACCENT
        assert tuple(frames[after_k][panel.y + 1, panel.x + 1]) == L.panel_color(i)
    assert tuple(frames[split_k][2, plan.frame_size[1] - 3]) == L.ACCENT  # the banner
    assert tuple(frames[after_k][2, plan.frame_size[1] - 3]) == L.HEADER_BG
    # Panel 2 (index 1) shows exactly path 2's scaled frame at each step before it ends.
    for k in (0, after_k, 20):
        s = plan.timeline[k]
        assert np.array_equal(frames[k][lay.content(1).slice()], raw[1][s])
    # Path 3 ends at step 14: from there on its panel is frozen (frame + badge + counters).
    short = plan.paths[2]
    k_end = plan.timeline.index(short.length)
    content, status = lay.content(2).slice(), lay.status(2).slice()
    assert not np.array_equal(frames[k_end][content], raw[2][short.length])  # the badge is on it
    assert np.array_equal(frames[k_end][content][-20:], raw[2][short.length][-20:])  # below the badge
    for k in range(k_end + 1, plan.n_frames):
        assert np.array_equal(frames[k][content], frames[k_end][content])
        assert np.array_equal(frames[k][status], frames[k_end][status])
    assert not np.array_equal(frames[k_end - 1][content], frames[k_end][content])


def test_parallel_workers_started_from_a_server_thread_give_the_same_frames():
    """The dashboard renders from a script thread: its workers come from a forkserver (xrl_core.engines.executors)."""
    import threading

    paths = acrobot_paths(split=2, lengths=(12, 9))
    plan = plan_grid_video(ACRO, paths, 2, fps=10, lead_in=1, hold_end_s=0.2)
    serial = list(iter_grid_frames(plan, workers=1))
    got = {}
    t = threading.Thread(target=lambda: got.update(frames=list(iter_grid_frames(plan, workers=2))))
    t.start()
    t.join(timeout=120)
    assert len(got["frames"]) == len(serial) and all(np.array_equal(a, b) for a, b in zip(serial, got["frames"]))


def test_parallel_workers_give_the_same_frames():
    paths = acrobot_paths(split=2, lengths=(12, 9, 15))
    plan = plan_grid_video(ACRO, paths, 2, fps=10, lead_in=1, hold_end_s=0.2)
    serial = list(iter_grid_frames(plan, workers=1))
    parallel = list(iter_grid_frames(plan, workers=2))
    assert len(serial) == len(parallel) == plan.n_frames
    assert all(np.array_equal(a, b) for a, b in zip(serial, parallel))
    # A single frame (a dashboard slider) equals the same frame of the stream.
    for k in (0, min(plan.split_frames), plan.n_frames - 1):
        assert np.array_equal(grid_frame(plan, k), serial[k])


def test_branches_must_share_the_original_prefix():
    paths = acrobot_paths(split=5)
    with pytest.raises(InvalidParameterError, match="does not start like the original"):
        plan_grid_video(ACRO, paths, 8)
    other_seed = RenderPath("x", 8, paths[1].actions, paths[1].rewards, False, False)
    with pytest.raises(InvalidParameterError):
        plan_grid_video(ACRO, [paths[0], other_seed], 5)


# -- encoders ---------------------------------------------------------------------------------------

def test_mp4_is_h264_yuv420p_with_every_frame(tmp_path):
    import imageio_ffmpeg

    paths = acrobot_paths(split=3, lengths=(12, 16, 8))
    out = compose_grid_video(ACRO, paths, 3, tmp_path / "v.mp4", fps=10, lead_in=2)
    plan = plan_grid_video(ACRO, paths, 3, fps=10, lead_in=2)
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    n = sum(1 for _ in reader)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert meta["size"] == (plan.frame_size[1], plan.frame_size[0])
    assert n == plan.n_frames
    # Cached by content: the same call again hands back the same file.
    cached = compose_grid_video(ACRO, paths, 3, fps=10, lead_in=2)
    assert cached.read_bytes() == out.read_bytes()


def test_gif_is_capped_in_size_and_rate(tmp_path):
    from PIL import Image

    paths = acrobot_paths(split=3, lengths=(12, 16, 8))
    out = compose_grid_video(ACRO, paths, 3, tmp_path / "v.gif", fps=30, lead_in=2)
    plan = plan_grid_video(ACRO, paths, 3, fps=30, fmt="gif", lead_in=2)
    assert plan.fps == 10 and plan.every == 3
    gif = Image.open(out)
    assert gif.size == (plan.frame_size[1], plan.frame_size[0]) and gif.size[0] <= 640
    # Pillow merges identical consecutive frames (the holds) into longer ones: compare play time.
    durations = []
    for i in range(gif.n_frames):
        gif.seek(i)
        durations.append(gif.info["duration"])
    assert sum(durations) == plan.n_frames * 100


@pytest.mark.parametrize("name", ["v.avi", "v.txt", "v"])
def test_unwritable_formats(tmp_path, name):
    with pytest.raises(UnsupportedFormatError, match=r"\.mp4.*\.gif.*\.png"):
        compose_grid_video(ACRO, acrobot_paths(), 5, tmp_path / name)
    with pytest.raises(UnsupportedFormatError, match=r"\.png"):
        frame_png(ACRO, acrobot_paths()[0], 0, tmp_path / name)


def test_missing_encoder_names_the_package(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails as if not installed
    with pytest.raises(MissingDependencyError, match="pip install imageio-ffmpeg"):
        compose_grid_video(ACRO, acrobot_paths(), 5, tmp_path / "v.mp4")


# -- stills -----------------------------------------------------------------------------------------

def test_frame_png_and_filmstrip(tmp_path):
    from PIL import Image

    path = acrobot_paths()[0]
    png = frame_png(ACRO, path, 7, tmp_path / "f.png")
    assert np.array_equal(np.asarray(Image.open(png).convert("RGB")), render_frame(ACRO, path, 7))
    strip = filmstrip(ACRO, path, [12, 3, 7], tmp_path / "s.png", importance=[0.5, 0.1, 0.2], scale=0.2)
    image = np.asarray(Image.open(strip).convert("RGB"))
    cell_w = 100 + 2 * L.BORDER
    assert image.shape[1] == L.GAP + 3 * (cell_w + L.GAP)
    assert image.shape[0] == L.GAP + 100 + L.STATUS_H + 2 * L.BORDER + L.GAP
    # Frames appear in step order: the first cell holds step 3.
    first = image[L.GAP + L.BORDER:L.GAP + L.BORDER + 100, L.GAP + L.BORDER:L.GAP + L.BORDER + 100]
    assert np.array_equal(first, render_frame(ACRO, path, 3, scale=0.2))
    with pytest.raises(InvalidParameterError, match="one per step"):
        filmstrip(ACRO, path, [1, 2], tmp_path / "t.png", importance=[0.3])


def test_lander_crash_badge():
    rng = np.random.default_rng(1)
    crash = make_path(LANDER, 4, rng.integers(0, 4, size=1000), "random")
    assert crash.terminated and crash.outcome(LANDER) == "crashed"
    plan = plan_grid_video(LANDER, [crash], crash.length - 2, fps=10, lead_in=0, hold_split_s=0, hold_end_s=0.2)
    last = list(iter_grid_frames(plan, workers=1))[-1]
    content = last[plan.layout.content(0).slice()]
    badge_rows = content[: content.shape[0] // 2]
    red = get_env_spec(LANDER).outcome_color("crashed")
    assert (badge_rows == np.array(red, np.uint8)).all(axis=2).sum() > 500


# -- the command line --------------------------------------------------------------------------------

def test_parse_actions_handles_names_with_commas():
    from xrl_core.cli.render_cmd import parse_actions

    llc = get_env_spec("LunarLanderContinuous-v3")
    names = llc.action_names
    assert parse_actions(f"{names[2]},0,{names[7].upper()}", llc) == (2, 0, 7)
    assert parse_actions("all", llc) == "all"
    with pytest.raises(InvalidParameterError, match="0: "):
        parse_actions("1,warp", get_env_spec(LANDER))
    with pytest.raises(InvalidParameterError):
        parse_actions("4", get_env_spec(LANDER))


def test_cli_render_png_video_and_errors(tiny_run, tmp_path, capsys):
    import imageio_ffmpeg

    from xrl_core.cli.main import main
    from xrl_core.data.dataset import load_dataset

    run = tiny_run(LANDER)
    ds = load_dataset(run.frozen_dataset, env_id=LANDER)
    traj = min(ds.trajectories, key=lambda t: t.length)
    base = ["render", "--env", LANDER, "--agent", str(run.agent_path), "--dataset", str(run.frozen_dataset),
            "--trajectory", str(traj.episode_id), "--quiet"]
    step = traj.length // 2

    assert main(base + ["--step", str(traj.length), "--out", str(tmp_path / "f.png")]) == 0
    assert main(base + ["--step", str(step), "--actions", "1,fire right engine", "--fps", "20",
                        "--scale", "0.25", "--out", str(tmp_path / "v.mp4")]) == 0
    meta = next(imageio_ffmpeg.read_frames(str(tmp_path / "v.mp4")))
    assert meta["codec"] == "h264" and meta["size"][0] % 16 == 0
    capsys.readouterr()

    for extra, message in [
        (["--step", str(step), "--out", str(tmp_path / "v.avi")], ".mp4"),
        (["--step", str(traj.length + 5), "--out", str(tmp_path / "v.mp4")], "outside episode"),
        (["--step", str(step), "--actions", "jump", "--out", str(tmp_path / "v.mp4")], "not an action"),
        # Once silently taken as the default (0), a 1-pixel PNG (-1), or an error naming panel_scale /
        # lead_in after the branches were played.
        (["--step", str(step), "--scale", "0", "--out", str(tmp_path / "v.mp4")], "--scale must lie in 0.05..2"),
        (["--step", str(step), "--scale", "-1", "--out", str(tmp_path / "s.png")], "--scale must lie in 0.05..2"),
        (["--step", str(step), "--scale", "100", "--out", str(tmp_path / "s.png")], "--scale must lie in 0.05..2"),
        (["--step", str(step), "--lead-in", "-5", "--out", str(tmp_path / "v.mp4")], "--lead-in must be 0 or more"),
        (["--step", str(step), "--hold", "0", "--out", str(tmp_path / "v.mp4")], "--hold must be at least 1"),
    ]:
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and message in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.png").exists()


def test_subtitles_write_importance_as_the_pages_do():
    """'I = 13,800' as the grids and sentences write it, not '1.38e+04'."""
    import numpy as np

    from xrl_core.render.captions import step_caption
    from xrl_core.data.trajectory import Trajectory

    traj = Trajectory(episode_id=0, seed=0, observations=np.zeros((3, 8), np.float32), actions=np.array([2, 0]),
                      rewards=np.zeros(2), terminated=True, truncated=False)
    caption = step_caption("LunarLander-v3", traj, np.array([13801.2, 0.5]))
    assert caption(0).endswith("I = 13,800") and caption(1).endswith("I = 0.5")
    assert caption(2) == "step 2 · the original has ended"
