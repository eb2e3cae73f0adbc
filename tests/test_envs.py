import numpy as np
import pytest

from xrl_core.envs.spec import ENVS, get_env_spec, make_env
from xrl_core.foundations.errors import UnknownNameError


def test_unknown_env_lists_supported_ones():
    with pytest.raises(UnknownNameError) as info:
        get_env_spec("LunarLander-v2")
    msg = str(info.value)
    assert "LunarLander-v3" in msg and "Acrobot-v1" in msg and "Did you mean" in msg


@pytest.mark.parametrize("env_id", ENVS.names())
def test_spec_matches_the_real_env(env_id):
    spec = get_env_spec(env_id)
    env = make_env(env_id)
    assert env.spec.max_episode_steps == spec.max_episode_steps
    if spec.is_continuous:
        assert spec.action_grid.shape == (spec.n_actions, env.action_space.shape[0])
        assert all(env.action_space.contains(a) for a in spec.action_grid)
    else:
        assert env.action_space.n == spec.n_actions
    env.close()


def test_continuous_grid_is_minus_one_zero_one_per_dimension():
    spec = get_env_spec("LunarLanderContinuous-v3")
    assert spec.n_actions == 9
    assert {tuple(a) for a in spec.action_grid} == {(m, l) for m in (-1, 0, 1) for l in (-1, 0, 1)}
    assert spec.grid_index(np.array([0.9, -0.7])) == spec.grid_index(np.array([1.0, -1.0]))


def test_outcomes():
    ll = get_env_spec("LunarLander-v3")
    assert ll.outcome(True, False, 100.0) == "landed"
    assert ll.outcome(True, False, -100.0) == "crashed"
    assert ll.outcome(False, True, 0.3) == "time limit"
    acro = get_env_spec("Acrobot-v1")
    assert acro.outcome(True, False, 0.0) == "goal reached"
    assert acro.is_success(-80, True) and not acro.is_success(-500, False)
    assert ll.is_success(200.0, True) and not ll.is_success(199.9, True)
