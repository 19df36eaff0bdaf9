"""``network.free_inputs=egocentric``: pi_free and its critics over the task's free features
alone (Ant: the observation without the torso's x and y)."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from recipes.common.config_check import ConfigError
from recipes.common.config_schemas import check_recipe_config, compose_recipe_config
from recipes.common.factories import make_sac_agent, network_inputs
from torchrl_safe.envs import make_env
from torchrl_safe.envs.ant import ant_body_features


@pytest.fixture(scope="module")
def ant_env():
    env = make_env("ant", constrained=False, seed=0)
    yield env
    env.close()


def test_the_config_gives_the_features_alone_on_ant_only(tmp_path):
    cfg = compose_recipe_config(
        "curriculum", [f"run_dir={tmp_path}", "task=ant", "network.free_inputs=egocentric"]
    )
    check_recipe_config(cfg, recipe="curriculum")
    assert network_inputs(cfg, "free_inputs") == (ant_body_features, False)
    default = compose_recipe_config("curriculum", [f"run_dir={tmp_path}", "task=ant"])
    assert network_inputs(default, "free_inputs") == (None, True)  # Ant has no task features
    cfg = compose_recipe_config(
        "curriculum", [f"run_dir={tmp_path}", "task=racecar", "network.free_inputs=egocentric"]
    )
    with pytest.raises(ConfigError, match="network.free_inputs=egocentric needs a task with"):
        check_recipe_config(cfg, recipe="curriculum")


def test_pi_free_and_its_critic_ignore_where_the_ant_is(ant_env):
    torch.manual_seed(0)
    actor, qvalue = make_sac_agent(
        ant_env, [32], "relu", ["observation"], features=ant_body_features, raw_inputs=False
    )
    td = ant_env.reset()
    moved = td.clone()
    moved["observation"][..., :2] += torch.tensor([7.0, -1.5])  # elsewhere in the corridor
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = actor(td.clone()), actor(moved.clone())
        assert torch.equal(a["action"], b["action"])
        assert torch.equal(qvalue(a)["state_action_value"], qvalue(b)["state_action_value"])
        # ... but not what its body does, and the critic reads the action
        lifted = td.clone()
        lifted["observation"][..., 2] += 0.1
        assert not torch.equal(actor(lifted)["action"], a["action"])
        other = a.clone()
        other["action"] = -other["action"]
        assert not torch.equal(
            qvalue(other)["state_action_value"], qvalue(a.clone())["state_action_value"]
        )
