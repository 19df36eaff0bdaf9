"""deploy / DeployedPolicy / DeployedMixture: the tensor-level actors equal the TensorDict
actors' deterministic actions, carry the hold state, share the networks, refuse what they
cannot reproduce."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import (
    InteractionType,
    NormalParamExtractor,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torch.distributions import Beta, Normal
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.modules.distributions import Delta, IndependentNormal, TanhDelta

from torchrl_safe.actors import (
    SAFE,
    DeployedMixture,
    DeployedPolicy,
    MixtureActor,
    deploy,
)
from torchrl_safe.models import MultiInputMLP

#: Racecar-like inputs: an observation and two context keys, one of them a set of points
KEYS = ["observation", "goal", "obstacles"]
SHAPES = {"observation": (4,), "goal": (2,), "obstacles": (3, 2)}
IN_FEATURES = 4 + 2 + 6
ACT = 2
LOW, HIGH = torch.tensor([-1.0, -0.5]), torch.tensor([1.0, 2.0])
BATCHES = [(), (2,), (2, 4)]


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # tiny nets on shared cores (see tests/actors/test_mixture.py)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class ScaledTanh(nn.Module):
    """pi_safe's head (recipes.common.factories.ScaledTanh): the real line onto the box."""

    def __init__(self, low, high):
        super().__init__()
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())

    def forward(self, x):
        return self.low + (self.high - self.low) * (torch.tanh(x) + 1) / 2


def mlp(out_features, head=None, scale=1.0):
    net = MultiInputMLP(
        [1, 1, 2],
        out_features=out_features,
        num_cells=[16, 16],
        activation_class=nn.ReLU,
        head=head,
        in_features=IN_FEATURES,
    )
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(scale)
    return net


def make_pi_safe():
    """Like the factories' deterministic pi_safe: a tanh MLP onto the action box."""
    return TensorDictModule(mlp(ACT, ScaledTanh(LOW, HIGH)), KEYS, ["action"])


def goal_in_car_frame(inputs):
    # derived inputs, as the tasks' policy_features (e.g. racecar_features)
    offset = inputs["goal"] - inputs["observation"][..., :2]
    return torch.cat([offset, (inputs["obstacles"] - inputs["goal"].unsqueeze(-2)).flatten(-2)], -1)


def make_pi_safe_with_features(raw_inputs: bool = True):
    # raw_inputs=False: the derived inputs alone, as network.safe_inputs=safety builds pi_safe
    net = MultiInputMLP(
        [1, 1, 2],
        out_features=ACT,
        num_cells=[16],
        activation_class=nn.Tanh,
        head=ScaledTanh(LOW, HIGH),
        in_features=(IN_FEATURES if raw_inputs else 0) + 8,
        features=goal_in_car_frame,
        input_names=KEYS,
        raw_inputs=raw_inputs,
    )
    return TensorDictModule(net, KEYS, ["action"])


def make_prob_actor(distribution_class=TanhNormal, low=LOW, high=HIGH, scale=1.0, **kwargs):
    """Like the factories' pi_free: a ProbabilisticActor over (loc, scale)."""
    head = NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=0.1)
    module = TensorDictModule(mlp(2 * ACT, head, scale), KEYS, ["loc", "scale"])
    dist_kwargs = {"low": low, "high": high, "tanh_loc": False}
    dist_kwargs.update(kwargs)
    if distribution_class is not TanhNormal:
        dist_kwargs = kwargs
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=Bounded(LOW, HIGH, (ACT,)),
        distribution_class=distribution_class,
        distribution_kwargs=dist_kwargs,
        default_interaction_type=InteractionType.RANDOM,
    )


def make_delta_actor():
    module = TensorDictModule(mlp(ACT), KEYS, ["param"])
    return ProbabilisticActor(module, in_keys=["param"], distribution_class=Delta)


def make_choice(scale=1.0):
    # an odd function of the inputs (tanh, no biases): over the symmetric random inputs
    # either choice is as likely, so a batch mixes them
    net = MultiInputMLP(
        [1, 1, 2], out_features=2, num_cells=[16], activation_class=nn.Tanh, in_features=12
    )
    with torch.no_grad():
        for name, p in net.named_parameters():
            p.mul_(0.0 if name.endswith("bias") else scale)
    return TensorDictModule(net, KEYS, ["choice_logits"])


def inputs(batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(*batch, *s, generator=g) for k, s in SHAPES.items()}


def td_of(x, batch):
    return TensorDict(dict(x), batch_size=batch)


def deterministic(actor, td):
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(td)


ACTORS = {
    "pi_safe (tanh MLP)": make_pi_safe,
    "pi_safe with task features": make_pi_safe_with_features,
    "pi_safe on features only": lambda: make_pi_safe_with_features(raw_inputs=False),
    "pi_free (TanhNormal, box)": make_prob_actor,
    "TanhNormal, [-1, 1]": lambda: make_prob_actor(low=-torch.ones(ACT), high=torch.ones(ACT)),
    "TanhNormal, saturated": lambda: make_prob_actor(scale=20.0),
    "TanhNormal, tanh_loc": lambda: make_prob_actor(tanh_loc=True, upscale=3.0),
    "TanhNormal, no safe_tanh": lambda: make_prob_actor(scale=20.0, safe_tanh=False),
    "IndependentNormal": lambda: make_prob_actor(IndependentNormal),
    "Normal": lambda: make_prob_actor(Normal),
    "Delta": make_delta_actor,
}


@pytest.mark.parametrize("batch", BATCHES, ids=str)
@pytest.mark.parametrize("name", list(ACTORS))
def test_deployed_policy_equals_the_deterministic_actor(name, batch):
    torch.manual_seed(0)
    actor = ACTORS[name]()
    policy = deploy(actor)
    assert isinstance(policy, DeployedPolicy)
    assert policy.in_keys == KEYS
    x = inputs(batch)
    expected = deterministic(actor, td_of(x, batch))["action"]
    with torch.no_grad():
        action = policy(*(x[k] for k in KEYS))
    assert action.shape == (*batch, ACT)
    torch.testing.assert_close(action, expected)
    # one dict or TensorDict of the inputs, by key, is the same call
    with torch.no_grad():
        torch.testing.assert_close(policy(x), expected)
        torch.testing.assert_close(policy(td_of(x, batch)), expected)


def test_the_saturated_tanh_normal_reaches_the_safe_tanh_clamp():
    # the case the clamp matters: TorchRL's SafeTanhTransform keeps the action off the bounds
    torch.manual_seed(0)
    actor = make_prob_actor(low=-torch.ones(ACT), high=torch.ones(ACT), scale=50.0)
    x = inputs((64,))
    expected = deterministic(actor, td_of(x, (64,)))["action"]
    assert expected.abs().max() < 1.0 and (expected.abs() > 0.999).any()
    with torch.no_grad():
        assert torch.equal(deploy(actor)(x), expected)


def test_the_real_factories_networks_deploy_on_reacher():
    """pi_free, pi_safe and the choice module exactly as the recipes build them."""
    from recipes.common.factories import make_policy_network, mlp_over
    from torchrl_safe.envs import get_task, make_env

    env = make_env("reacher", seed=0)
    keys = ["observation", *get_task("reacher").context_keys]
    torch.manual_seed(0)
    pi_free = make_policy_network(env, [32, 32], "relu", keys)
    pi_safe = make_policy_network(env, [32], "relu", keys, stochastic=False)
    choice = TensorDictModule(mlp_over(env, keys, 2, [16], "relu"), keys, ["choice_logits"])
    batch = (2, 4)
    td = env.fake_tensordict().expand(batch).clone()
    env.close()
    for k in keys:
        td.set(k, torch.randn_like(td.get(k)))
    with torch.no_grad():
        for module in (pi_free, pi_safe, choice):
            module(td.clone())  # the lazy first layers
    mixture = MixtureActor(choice, [pi_free, pi_safe], prefer=SAFE, prefer_threshold=0.4)
    for actor in (pi_free, pi_safe, mixture):
        expected = deterministic(actor, td.clone())["action"]
        with torch.no_grad():
            torch.testing.assert_close(deploy(actor)(td), expected)


MIXTURES = {
    "argmax": {},
    "chosen": {"evaluate": "chosen"},
    "prefer": {"prefer": SAFE, "prefer_threshold": 0.3},
    "prefer, chosen": {"prefer": SAFE, "prefer_threshold": 0.3, "evaluate": "chosen"},
    # pi_free only where c(FREE | s) > 0.7 (with two policies: SAFE elsewhere)
    "gated": {"gated": 0, "gate_threshold": 0.7},
    "gated, prefer": {"gated": 0, "gate_threshold": 0.6, "prefer": SAFE, "prefer_threshold": 0.3},
    "sample": {"mode": "sample"},  # argmax under a deterministic exploration type
}


def make_mixture(choice_scale=3.0, **kwargs):
    torch.manual_seed(0)
    return MixtureActor(make_choice(choice_scale), [make_prob_actor(), make_pi_safe()], **kwargs)


@pytest.mark.parametrize("batch", BATCHES, ids=str)
@pytest.mark.parametrize("name", list(MIXTURES))
def test_deployed_mixture_equals_the_deterministic_mixture(name, batch):
    mixture = make_mixture(**MIXTURES[name])
    deployed = deploy(mixture, return_choice=True)
    assert isinstance(deployed, DeployedMixture)
    assert deployed.in_keys == KEYS
    for seed in range(3):
        x = inputs(batch, seed)
        td = deterministic(mixture, td_of(x, batch))
        with torch.no_grad():
            action, choice = deployed(*(x[k] for k in KEYS))
            torch.testing.assert_close(deployed(x)[0], action)
        torch.testing.assert_close(action, td["action"])
        assert choice.dtype == torch.int64 and torch.equal(choice, td["choice"])
        with torch.no_grad():
            torch.testing.assert_close(deploy(mixture)(*(x[k] for k in KEYS)), td["action"])
            choice_only, hold = deployed.choose(x)
        assert torch.equal(choice_only, td["choice"]) and hold is None


def test_a_batch_mixing_both_choices_selects_per_element():
    for evaluate in ("all", "chosen"):
        mixture = make_mixture(evaluate=evaluate)
        x = inputs((2, 4))
        td = deterministic(mixture, td_of(x, (2, 4)))
        assert set(td["choice"].flatten().tolist()) == {0, 1}  # the case under test
        with torch.no_grad():
            torch.testing.assert_close(deploy(mixture)(x), td["action"])


def test_the_choice_module_and_sub_policies_are_deployed_modules():
    mixture = make_mixture()
    deployed = deploy(mixture)
    x = inputs((3,))
    td = deterministic(mixture, td_of(x, (3,)))
    with torch.no_grad():
        torch.testing.assert_close(deployed.choice(x), td["choice_logits"])
        for i, policy in enumerate(mixture.policies):
            expected = deterministic(policy, td_of(x, (3,)))["action"]
            torch.testing.assert_close(deployed.policies[i](x), expected)


@pytest.mark.parametrize("evaluate", ["all", "chosen"])
@pytest.mark.parametrize("batch", BATCHES, ids=str)
def test_the_hold_state_carried_by_hand_equals_the_mixtures(batch, evaluate):
    # the TensorDict mixture reads and writes "choice_hold" in the tensordict, which its
    # primer carries from step to step; the deployed one takes and returns it as a tensor
    mixture = make_mixture(
        choice_scale=3.0, prefer=SAFE, prefer_threshold=0.5, hold_steps=2, evaluate=evaluate
    )
    deployed = deploy(mixture, return_choice=True)
    hold, carried, held = None, None, 0
    for t in range(8):
        x = inputs(batch, seed=t)
        td = td_of(x, batch)
        if carried is not None:
            td.set("choice_hold", carried)
        td = deterministic(mixture, td)
        carried = td["choice_hold"]
        with torch.no_grad():
            action, choice, hold = deployed(*(x[k] for k in KEYS), hold=hold)
            logits = deployed.choice(x)
        torch.testing.assert_close(action, td["action"])
        assert torch.equal(choice, td["choice"])
        assert hold.dtype == torch.int64 and torch.equal(hold, carried)
        # steps where the hold overrode the per-step rule
        held += int((choice != logits.argmax(-1)).sum())
    assert held > 0  # the case under test
    # without return_choice: (action, hold)
    with torch.no_grad():
        action, hold = deploy(mixture)(x, hold=torch.zeros(batch, dtype=torch.int64))
    assert hold.shape == batch


def test_the_hold_state_equals_the_primer_carried_state_in_a_rollout():
    """A real env with the mixture's primer: two episodes, replayed through the deployed one."""
    from torchrl_safe.envs import make_env

    torch.manual_seed(0)

    def every_fourth_step_safe(step_count):
        safe = (step_count.squeeze(-1) % 4 == 0).float()
        return torch.stack([1.0 - safe, safe], -1) * 4.0

    choice = TensorDictModule(every_fourth_step_safe, ["step_count"], ["choice_logits"])
    env = make_env("reacher", seed=0)
    keys = ["observation", "goal"]
    spec = env.full_observation_spec_unbatched
    net = MultiInputMLP.from_spec(
        spec, keys, out_features=2 * ACT, num_cells=[16], head=NormalParamExtractor()
    )
    free = ProbabilisticActor(
        TensorDictModule(net, keys, ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
    )
    safe_net = MultiInputMLP.from_spec(spec, keys, out_features=ACT, num_cells=[8])
    safe = TensorDictModule(safe_net, keys, ["action"])
    with torch.no_grad():
        for m in (free, safe):
            m(env.fake_tensordict())
    mixture = MixtureActor(choice, [free, safe], prefer=SAFE, hold_steps=2)
    env.append_transform(mixture.make_tensordict_primer())
    deployed = deploy(mixture, return_choice=True)
    assert deployed.in_keys == ["step_count", "observation", "goal"]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(2):  # the second episode starts with the hold at 0 again
            rollout = env.rollout(9, mixture)
            assert rollout["choice_hold"].tolist() == [2, 1, 0, 0, 2, 1, 0, 0, 2]
            hold = None  # an episode's start
            for t in range(9):
                action, choice, hold = deployed(rollout[t], hold=hold)
                torch.testing.assert_close(action, rollout["action"][t])
                assert choice.item() == rollout["choice"][t].item()
                assert hold.item() == rollout["choice_hold"][t].item()
    env.close()


def test_the_deployed_modules_share_the_actors_parameters():
    torch.manual_seed(0)
    actor = make_prob_actor()
    policy = deploy(actor)
    assert {id(p) for p in policy.parameters()} == {id(p) for p in actor.parameters()}
    x = inputs((5,))
    with torch.no_grad():
        before = policy(x)
    # a state dict loaded into the actor after deploying: the deployed module follows
    other = make_prob_actor()
    actor.load_state_dict(other.state_dict())
    expected = deterministic(other, td_of(x, (5,)))["action"]
    with torch.no_grad():
        after = policy(x)
    torch.testing.assert_close(after, expected)
    assert not torch.allclose(after, before)
    # and an in-place update (an optimiser step)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.1)
        torch.testing.assert_close(policy(x), deterministic(actor, td_of(x, (5,)))["action"])

    mixture = make_mixture(prefer=SAFE, hold_steps=1)
    deployed = deploy(mixture)
    assert {id(p) for p in deployed.parameters()} == {id(p) for p in mixture.parameters()}
    mixture.load_state_dict(make_mixture(choice_scale=-3.0).state_dict())
    with torch.no_grad():
        action, _ = deployed(x)
    torch.testing.assert_close(action, deterministic(mixture, td_of(x, (5,)))["action"])


def test_only_the_modules_the_action_depends_on_run():
    class Explodes(nn.Module):
        def forward(self, *args):
            raise AssertionError("a module the action does not need ran")

    actor = TensorDictSequential(
        make_pi_safe(), TensorDictModule(Explodes(), ["observation", "action"], ["value"])
    )
    x = inputs((3,))
    with torch.no_grad():
        expected = deterministic(actor.module[0], td_of(x, (3,)))["action"]
        torch.testing.assert_close(deploy(actor)(x), expected)
    with pytest.raises(KeyError, match="does not write 'value_2'"):
        DeployedPolicy(actor, out_key="value_2")
    # another out_key: the value head is what runs now
    with pytest.raises(AssertionError, match="does not need ran"):
        DeployedPolicy(actor, out_key="value")(x)


class NotAnActor(TensorDictModuleBase):
    in_keys, out_keys = ["observation"], ["action"]

    def forward(self, td):
        return td


@pytest.mark.parametrize(
    "make, error, match",
    [
        (lambda: nn.Linear(3, 2), TypeError, r"actor must be a TensorDictModule"),
        (lambda: NotAnActor(), TypeError, r"actor must be .*got NotAnActor"),
        (
            lambda: make_prob_actor(Beta),
            TypeError,
            r"actor.module\[1\] has distribution_class=Beta.*TanhNormal, IndependentNormal",
        ),
        (
            lambda: ProbabilisticActor(
                TensorDictModule(mlp(ACT), KEYS, ["param"]),
                in_keys=["param"],
                distribution_class=TanhDelta,
            ),
            TypeError,
            r"distribution_class=TanhDelta",
        ),
        (
            lambda: ProbabilisticActor(
                TensorDictModule(mlp(2 * ACT, NormalParamExtractor()), KEYS, ["loc", "scale"]),
                in_keys=["loc", "scale"],
                spec=Bounded(LOW, HIGH, (ACT,)),
                distribution_class=TanhNormal,
                safe=True,
            ),
            ValueError,
            r"safe=True",
        ),
        (
            lambda: make_prob_actor(IndependentNormal, tanh_loc=True),
            ValueError,
            r"tanh_loc=True",
        ),
        (
            lambda: TensorDictModule(mlp(ACT), {"observation": "x"}, ["action"]),
            ValueError,
            r"dict in_keys",
        ),
    ],
)
def test_actors_it_cannot_reproduce_are_refused_when_deploying(make, error, match):
    with pytest.raises(error, match=match):
        deploy(make())


def test_a_mixtures_undeployable_part_is_named():
    free = NotAnActor()
    choice = TensorDictModule(nn.Linear(4, 2), ["observation"], ["choice_logits"])
    safe = TensorDictModule(nn.Linear(4, 2), ["observation"], ["action"])
    with pytest.raises(TypeError, match=r"mixture.policies\[0\] must be .*got NotAnActor"):
        deploy(MixtureActor(choice, [free, safe]))
    bad_choice = TensorDictModule(nn.Linear(4, 2), ["observation"], ["logits"])
    with pytest.raises(KeyError, match="mixture.choice_module does not write 'choice_logits'"):
        deploy(MixtureActor(bad_choice, [safe, safe]))
    with pytest.raises(TypeError, match="mixture must be a MixtureActor"):
        DeployedMixture(safe)
    with pytest.raises(ValueError, match="return_choice=True needs a MixtureActor"):
        deploy(safe, return_choice=True)


def test_bad_inputs_raise_clear_errors():
    policy = deploy(make_pi_safe())
    x = inputs((2,))
    with pytest.raises(TypeError, match=r"takes 3 tensors, in the order of in_keys"):
        policy(x["observation"], x["goal"])
    with pytest.raises(TypeError, match="the input for 'goal' must be a tensor"):
        policy(x["observation"], [0.0, 1.0], x["obstacles"])
    with pytest.raises(KeyError, match=r"the inputs lack \['obstacles'\]"):
        policy({"observation": x["observation"], "goal": x["goal"]})

    no_hold = deploy(make_mixture())
    with pytest.raises(ValueError, match="no hold"):
        no_hold(x, hold=torch.zeros(2, dtype=torch.int64))
    mixture = deploy(make_mixture(prefer=SAFE, hold_steps=2))
    with pytest.raises(TypeError, match="hold must be an int64 tensor"):
        mixture(x, hold=torch.zeros(2))
    with pytest.raises(ValueError, match=r"hold must have the batch shape \[2\]"):
        mixture(x, hold=torch.zeros(3, dtype=torch.int64))
    assert torch.equal(mixture.initial_hold(2), torch.zeros(2, dtype=torch.int64))
    wide = MixtureActor(
        TensorDictModule(mlp(3), KEYS, ["choice_logits"]), [make_pi_safe(), make_pi_safe()]
    )
    with pytest.raises(ValueError, match=r"logits of shape \[\*batch, 2\]"):
        deploy(wide)(x)


@pytest.mark.parametrize("batch", [(), (2, 4)], ids=str)
def test_fused_and_module_calls_give_the_same_actions(batch):
    x = inputs(batch)
    for make in (make_pi_safe, make_prob_actor, make_delta_actor):
        torch.manual_seed(0)
        actor = make()
        fused, modules = deploy(actor), deploy(actor, fuse=False)
        torch.testing.assert_close(fused(x), modules(x))
    mixture = make_mixture(prefer=SAFE, hold_steps=2)
    (a, h), (b, k) = deploy(mixture)(x), deploy(mixture, fuse=False)(x)
    torch.testing.assert_close(a, b)
    assert torch.equal(h, k)


def test_a_layer_with_hooks_runs_them_unfused():
    torch.manual_seed(0)
    actor = make_pi_safe()
    calls = []
    layer = actor.module.mlp[0]
    layer.register_forward_hook(lambda module, args, out: calls.append(out.shape) or out * 2.0)
    x = inputs((3,))
    expected = deterministic(actor, td_of(x, (3,)))["action"]
    calls.clear()
    torch.testing.assert_close(deploy(actor, fuse=False)(x), expected)
    assert calls == [(3, 16)]
    calls.clear()
    deploy(actor)(x)  # fused: the layer's math runs directly, its hooks do not (documented)
    assert calls == []


def test_inference_mode_is_the_default_and_can_be_turned_off():
    torch.manual_seed(0)
    actor = make_prob_actor()
    x = inputs((3,))
    action = deploy(actor)(x)
    assert action.is_inference() and not action.requires_grad
    # in the caller's autograd mode, gradients reach the actor's (shared) parameters
    policy = deploy(actor, inference_mode=False)
    assert not policy(x).is_inference()
    policy(x).sum().backward()
    assert all(p.grad is not None for p in actor.module[0].parameters())
    mixture = deploy(make_mixture(), inference_mode=False)
    assert not mixture(x).is_inference()
    assert not mixture.policies[0].inference_mode
    with pytest.raises(TypeError, match="fuse must be a bool"):
        deploy(actor, fuse=1)
    with pytest.raises(TypeError, match="inference_mode must be a bool"):
        DeployedMixture(make_mixture(), inference_mode=None)


def test_parameters_replaced_in_the_actor_are_followed():
    # load_state_dict(assign=True) replaces the parameter objects: the fused layers read the
    # module's parameters at every call, so they follow too
    torch.manual_seed(0)
    actor = make_pi_safe()
    policy = deploy(actor)
    other = make_pi_safe()
    actor.load_state_dict(other.state_dict(), assign=True)
    x = inputs((5,))
    torch.testing.assert_close(policy(x), deterministic(other, td_of(x, (5,)))["action"])
    # and .to() on the deployed module converts the actor's networks with it
    policy.double()
    assert all(p.dtype == torch.float64 for p in actor.parameters())
    x64 = {k: v.double() for k, v in x.items()}
    torch.testing.assert_close(policy(x64), deterministic(actor, td_of(x64, (5,)))["action"])


def test_copying_or_pickling_a_deployed_module_is_refused():
    # a copy would keep computing with the original actor's networks: refused, not silent
    import copy
    import pickle

    for deployed in (deploy(make_pi_safe()), deploy(make_mixture())):
        with pytest.raises(TypeError, match="cannot be pickled or copied"):
            copy.deepcopy(deployed)
        with pytest.raises(TypeError, match="cannot be pickled or copied"):
            pickle.dumps(deployed)


def select(choice, actions):
    # the action of the chosen sub-policy, per element, by indexing
    stacked = torch.stack(actions, -2)  # [*B, n, *action_shape]
    index = choice[..., None, None].expand(*choice.shape, 1, stacked.shape[-1])
    return stacked.gather(-2, index).squeeze(-2)


def exact(action, expected, evaluate, batch):
    if evaluate == "chosen" and batch:
        # each sub-policy runs on its part of the batch, where a matrix product of other
        # sizes may round differently
        torch.testing.assert_close(action, expected)
    else:
        assert torch.equal(action, expected)


@pytest.mark.parametrize("evaluate", ["all", "chosen"])
@pytest.mark.parametrize("batch", BATCHES, ids=str)
def test_the_mixture_runs_its_networks_on_one_concatenation_exactly(batch, evaluate):
    # the choice MLP, pi_free and pi_safe read the same keys with the same event dims: the
    # mixture concatenates the inputs once and runs the three networks on it, and selects
    # with where; the actions are exactly those of the sub-policies deployed alone
    mixture = make_mixture(evaluate=evaluate)
    deployed = deploy(mixture, return_choice=True)
    for seed in range(3):
        x = inputs(batch, seed)
        with torch.no_grad():
            action, choice = deployed(x)
            logits = deployed.choice(x)
            actions = [policy(x) for policy in deployed.policies]
        assert torch.equal(choice, logits.argmax(-1))
        exact(action, select(choice, actions), evaluate, batch)
        torch.testing.assert_close(action, deterministic(mixture, td_of(x, batch))["action"])


@pytest.mark.parametrize("evaluate", ["all", "chosen"])
@pytest.mark.parametrize("batch", BATCHES, ids=str)
def test_networks_over_other_inputs_run_on_their_own(batch, evaluate):
    # three sub-policies: one over all keys, one with derived features (its concatenation
    # is its own), one over a subset of the keys (another concatenation); a stacked
    # selection over three
    torch.manual_seed(0)
    over_two = MultiInputMLP(
        [1, 1], out_features=ACT, num_cells=[8], activation_class=nn.Tanh, in_features=6
    )
    policies = [
        make_pi_safe(),
        make_pi_safe_with_features(),
        TensorDictModule(over_two, ["observation", "goal"], ["action"]),
    ]
    choice = TensorDictModule(mlp(3, scale=3.0), KEYS, ["choice_logits"])
    mixture = MixtureActor(choice, policies, evaluate=evaluate)
    deployed = deploy(mixture, return_choice=True)
    chosen = set()
    for seed in range(4):
        x = inputs(batch, seed)
        td = deterministic(mixture, td_of(x, batch))
        with torch.no_grad():
            action, choice = deployed(x)
            actions = [policy(x) for policy in deployed.policies]
        assert torch.equal(choice, td["choice"])
        exact(action, select(choice, actions), evaluate, batch)
        torch.testing.assert_close(action, td["action"])
        chosen.update(choice.flatten().tolist())
    assert len(chosen) > 1


@pytest.mark.parametrize("evaluate", ["all", "chosen"])
def test_the_mixture_follows_updates_of_its_networks(evaluate):
    # in-place (an optimiser step) and assigned (load_state_dict(assign=True)) parameters of
    # the choice module and the sub-policies, through the shared concatenation
    mixture = make_mixture(evaluate=evaluate)
    deployed = deploy(mixture)
    for batch in BATCHES:
        x = inputs(batch, seed=1)
        with torch.no_grad():
            for p in mixture.parameters():
                p.add_(0.05 * torch.randn_like(p))
            torch.testing.assert_close(
                deployed(x), deterministic(mixture, td_of(x, batch))["action"]
            )
        mixture.load_state_dict(make_mixture(choice_scale=-3.0).state_dict(), assign=True)
        with torch.no_grad():
            torch.testing.assert_close(
                deployed(x), deterministic(mixture, td_of(x, batch))["action"]
            )


def test_a_sub_policy_returning_a_wrong_number_of_outputs_is_reported():
    class Pair(nn.Module):
        def forward(self, *inputs):
            return inputs[0][..., :ACT], inputs[0][..., :ACT], inputs[0][..., :ACT]

    actor = TensorDictModule(Pair(), KEYS, ["action", "other"])
    with pytest.raises(RuntimeError, match=r"returned 3 outputs for its 2 out_keys"):
        deploy(actor)(inputs(()))
