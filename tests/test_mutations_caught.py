"""Mutations the suite missed (issue 28), each now caught by a known answer."""

from __future__ import annotations

import shutil
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest

from xrl_core import fidelity as fid
from xrl_core.assets import bundled
from xrl_core.envs import get_env_spec


def test_a_random_window_lands_on_every_position_the_last_one_too():
    rng = np.random.default_rng(0)
    starts = [fid.random_window(7, 3, rng)[0] for _ in range(2000)]
    counts = np.bincount(starts, minlength=5)
    assert len(counts) == 5 and counts.min() > 300  # positions 0..4 (4 = the last), about 400 each
    assert max(fid.random_window(3, 3, rng) for _ in range(5)) == (0, 2)  # a window as long as the episode


def test_a_checkpoint_weight_changed_under_its_checksum_is_refused(tmp_path):
    """Finite, right shape and dtype, one weight nudged: only the checksum can tell, and it must."""
    from xrl_core.checkpoints import CheckpointError, open_checkpoints

    source = bundled("Acrobot-v1").folder / "checkpoints.npz"
    target = tmp_path / "checkpoints.npz"
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w") as zout:
        names = zin.namelist()
        victim = next(n for n in names if n.startswith("c") and n.endswith(".npy"))
        for name in names:
            data = zin.read(name)
            if name == victim:
                import io

                arr = np.load(io.BytesIO(data), allow_pickle=False)
                arr = arr.copy()
                arr.flat[0] = np.nextafter(arr.flat[0], np.float32(np.inf))
                buf = io.BytesIO()
                np.save(buf, arr, allow_pickle=False)
                data = buf.getvalue()
            zout.writestr(name, data)
    open_checkpoints(source, "Acrobot-v1")  # the original opens
    with pytest.raises(CheckpointError, match="does not match its checksum"):
        open_checkpoints(target, "Acrobot-v1")
    shutil.rmtree(tmp_path, ignore_errors=True)


def _verdict(n: int, better: int, worse: int) -> str:
    from xrl_core.counterfactuals import verdict

    comps = [{"step": 3, "action_index": i, "action_name": f"a{i}", "compared": c, "rule": "near-tie",
              "return_change": {"better": 5.0, "worse": -5.0, "equal": 0.0}[c], "mean_return": 0.0,
              "null_return": 0.0, "samples": 1, "low": None, "high": None}
             for i, c in enumerate(["better"] * better + ["worse"] * worse + ["equal"] * (n - better - worse))]
    summary = {"total": n, "better": better, "worse": worse, "equal": n - better - worse, "rule": "near-tie",
               "samples": 1}
    result = SimpleNamespace(summary=summary, comparisons=comps, played_by={}, config={}, branch_steps=[],
                             original={"return": 0.0}, nulls=[])
    return verdict(result, get_env_spec("LunarLander-v3"))


@pytest.mark.parametrize("n,better,closer_look", [(4, 1, False), (3, 1, True), (20, 5, False), (20, 6, True)])
def test_the_closer_look_sentence_starts_above_a_quarter_better(n, better, closer_look):
    """"deserve a closer look" where more than a quarter of the alternatives did better: at exactly a
    quarter not, just above it yes (a threshold moved either way fails one case)."""
    text = _verdict(n, better, 0)
    assert ("deserve a closer look" in text) is closer_look, text
