"""How the app shows a user-caused error: the core's message in the app's words, a hint, never a traceback."""

from __future__ import annotations

import os
import re
from contextlib import contextmanager

import streamlit as st

from xrl_core.agents.checkpoints import CheckpointError
from xrl_core.explain import uploads
from xrl_core.foundations.errors import (
    AgentLoadError,
    AssetNotFoundError,
    DatasetError,
    InvalidParameterError,
    MissingDependencyError,
    NotRenderableError,
    NotReplayableError,
    ReplayMismatchError,
    SpaceMismatchError,
    StepOutOfRangeError,
    TrajectoryNotFoundError,
    UnknownNameError,
    UnsupportedFormatError,
    UnsupportedSpaceError,
    XRLError,
)

HINTS: list[tuple[type, str]] = [
    (SpaceMismatchError, "Pick the environment the agent was trained on in the sidebar, or upload an agent for this one."),
    (AgentLoadError, ("Upload the .zip written by stable-baselines3's model.save() (PPO, A2C, DQN, SAC or TD3), or an"
                      " RL Zoo run folder zipped whole.")),
    (NotReplayableError, ("Pick an episode that carries its reset seed (the dataset's others), or re-collect the"
                          " episodes on Bring your own.")),
    (NotRenderableError, "This environment draws no rgb_array frames, so there is no video; the tables still work."),
    (TrajectoryNotFoundError, "Pick an episode from the Ranked trajectories page; ids are listed there."),
    # Before DatasetError, its base class, so the more precise hint wins.
    (CheckpointError, "Choose 'the final agent' to play the branches, or keep the training run's checkpoints.npz"
                      " beside its dataset."),
    (DatasetError, ("Use a Parquet dataset written by xrl or a zipped Minari dataset, or collect one on the Bring"
                    " your own page.")),
    (AssetNotFoundError, "Choose another dataset in the sidebar, or rebuild the bundled assets (docs/ASSETS.md)."),
    (StepOutOfRangeError, "Choose a step between 0 and the trajectory's length minus one."),
    (InvalidParameterError, "Change the value in the sidebar or the form above; the limits are in the help text."),
    (UnknownNameError, "Choose one of the names offered in the sidebar."),
    (UnsupportedSpaceError, "Choose another Q-estimator (tabular works for every agent)."),
    (ReplayMismatchError, "The dataset was recorded with another environment version; re-collect it on Bring your own."),
    (MissingDependencyError, "Install the package named above into the app's Python environment."),
    (UnsupportedFormatError, "Use one of the formats listed above."),
]


# The core's messages are written for the command line and may name its flags; the app says where
# to click instead. Specific wordings first; any flag left is then named without its dashes.
UI_WORDING: list[tuple[str, str]] = [
    (r"use --q-estimator (\w+) or (\w+)", r"choose the \1 or \2 Q-estimator in the sidebar"),
    (r",? ?pass --trust-agent", ", tick 'I trust this file' on the Bring your own page"),
    (r"(branch with |use )?--policy final", "let the final agent play the branches"),
    (r"pass --checkpoints FILE|\(--checkpoints FILE\)", "keep the run's checkpoints.npz beside its dataset"),
    (r" ?\(--agent\)", ""),
    (r"use --env ([\w.-]+)", r"choose \1 in the sidebar"),
    (r"pass the env it was trained on", "choose the env it was trained on"),
    (r" ?\(--algo [^)]*\)|;? ?if it is another algorithm pass --algo", ""),
    (r"loosen or drop --filter", "loosen the filter"),
    (r"`?xrl collect( --verify)?`?", "the Bring your own page"),
    (r"--([a-z][a-z-]*)", lambda m: m.group(1).replace("-", " ")),
]


def ui_message(text: str) -> str:
    """A core error message in the app's words: no command-line flags (the CLI keeps its own)."""
    for pattern, repl in UI_WORDING:
        text = re.sub(pattern, repl, text)
    return text


# On Bring your own the env is chosen on the page, not in the sidebar.
BYO_HINTS: list[tuple[type, str]] = [
    (SpaceMismatchError, ("Choose the environment the agent was trained on under 'Environment of your agent and"
                          " data' above, then upload it again.")),
    (uploads.ArchiveError, ("Zip the folder itself again (plain files with relative names, no links) and upload"
                            " that zip, or upload the model .zip written by model.save().")),
    (uploads.UploadTooLargeError, "Upload a smaller file: keep fewer episodes, or use the command line (xrl)"
                                  " for files this large."),
]


def hint_for(exc: BaseException, hints: list[tuple[type, str]] = ()) -> str:
    for cls, hint in [*hints, *HINTS]:
        if isinstance(exc, cls):
            return hint
    return "Check the selection in the sidebar and try again."


def show_error(exc: BaseException, hint: str | None = None, where=st, hints: list[tuple[type, str]] = ()) -> None:
    """A user-caused error as ``st.error`` with a hint; never a traceback.

    Server paths of uploaded files are shown as the names they were uploaded under, and the text is
    escaped, so a file name cannot inject markdown (links, images) into the page.
    """
    where.error(uploads.safe_markdown(ui_message(public_message(str(exc) or type(exc).__name__))),
                icon=":material/error:")
    where.caption(f"Hint: {hint or hint_for(exc, hints)}")


def public_message(text: str) -> str:
    """``text`` with every uploaded file's server path replaced by its uploaded name."""
    names = st.session_state.get("_upload_names", {})
    for path in sorted(names, key=len, reverse=True):
        text = text.replace(path, names[path])
    d = st.session_state.get("_session_dir")
    if d:
        text = text.replace(str(d) + os.sep, "")
    return text


@contextmanager
def user_errors(hint: str | None = None, stop: bool = True, where=st, hints: list[tuple[type, str]] = ()):
    """Show an :class:`XRLError` raised inside the block with a hint (``hints`` before the app's own, by
    error class), then stop the page (or carry on)."""
    try:
        yield
    except XRLError as exc:
        show_error(exc, hint, where, hints)
        if stop:
            st.stop()
