import copy

import pytest
import torch

from tests.conftest import tiny
from workers.auxiliary import aux_target, parse_objective
from workers.ofenet import AuxLearner, Features, OFENet, OFENetConfig
from workers.trial import Trial


@pytest.mark.parametrize(("obs", "act", "layers", "units", "z_o", "z_oa"), [
    (3, 1, 2, 10, 23, 44),      # Pendulum-v1
    (11, 3, 6, 40, 251, 494),   # Hopper-v2
    (17, 6, 8, 30, 257, 503),   # HalfCheetah-v2
    (31, 4, 8, 30, 271, 515),   # FetchSlideDense-v1
])
def test_table_1_representation_sizes(obs, act, layers, units, z_o, z_oa):
    net = OFENet(obs, act, obs, layers=layers, units=units, cfg=OFENetConfig()).eval()
    o, a = torch.randn(4, obs), torch.randn(4, act)
    zo = net.z_o(o)
    zoa = net.z_oa(zo, a)
    assert (net.z_o_dim, net.z_oa_dim) == (z_o, z_oa)
    assert zo.shape == (4, z_o) and zoa.shape == (4, z_oa)
    assert net(o, a).shape == (4, obs)


def test_table_1_humanoid_from_the_real_env_without_contact_forces():
    # Table 1's dim(o) = 292 is Humanoid-v2's observation without contact forces; on v5 the same
    # observation is 270 dims (gymnasium's default, with them, is 348). The trial builds the real env.
    trial = Trial(tiny(env="Humanoid-v2", aux="fsp", ofenet=OFENetConfig(layers=8, units=30)))
    try:
        assert trial.info.obs_dim == 270 and trial.info.act_dim == 17
        assert (trial.ofenet.z_o_dim, trial.ofenet.z_oa_dim) == (270 + 8 * 30, 270 + 8 * 30 + 17 + 8 * 30)
        assert trial.ofenet.head.out_features == 270  # fsp predicts the whole (contact-free) observation
    finally:
        trial.close()


def test_densenet_concatenation_keeps_raw_inputs_in_the_representation():
    net = OFENet(3, 1, 3, layers=2, units=10, cfg=OFENetConfig()).eval()
    o, a = torch.randn(5, 3), torch.randn(5, 1)
    zo = net.z_o(o)
    zoa = net.z_oa(zo, a)
    # Each block puts its new features in front of its input: the raw input ends each vector.
    assert torch.equal(zo[:, -3:], o)
    assert torch.equal(zoa[:, -4:], torch.cat([zo, a], -1)[:, -4:])


def test_block_is_linear_batchnorm_swish():
    net = OFENet(3, 1, 3, layers=1, units=4, cfg=OFENetConfig())
    block = net.phi_o[0]
    assert isinstance(block.linear, torch.nn.Linear)
    assert isinstance(block.norm, torch.nn.BatchNorm1d)
    assert isinstance(block.act, torch.nn.SiLU)
    assert isinstance(OFENet(3, 1, 3, layers=1, units=4, cfg=OFENetConfig(batch_norm=False)).phi_o[0].norm,
                      torch.nn.Identity)


def test_agent_sees_batchnorm_running_statistics():
    net = OFENet(3, 1, 3, layers=2, units=10, cfg=OFENetConfig())
    features = Features(net, 3, 1)
    x = torch.randn(8, 3) * 5 + 3
    with features.agent_view():
        assert not net.training
        single = features.z_o(x[:1])
        batched = features.z_o(x)
    assert torch.allclose(single[0], batched[0], atol=1e-6)  # eval mode: no batch statistics


def _agent_params(agent) -> dict[str, torch.Tensor]:
    nets = ["actor", "critic", "critic_target"] + (["actor_target"] if hasattr(agent, "actor_target") else [])
    out = {f"{n}.{k}": v.clone() for n in nets for k, v in getattr(agent, n).state_dict().items()}
    if hasattr(agent, "log_alpha"):
        out["log_alpha"] = agent.log_alpha.detach().clone()
    return out


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_agent_update_leaves_every_ofenet_parameter_and_statistic_unchanged(algo):
    trial = Trial(tiny(algo=algo, steps=200, warmup_steps=100))
    for _ in range(100):
        trial._env_step()
    batch = trial.buffer.sample(32)
    before = copy.deepcopy(trial.ofenet.state_dict())  # weights and BatchNorm running stats
    changed = _agent_params(trial.agent)
    for _ in range(4):  # both TD3 branches (critic only, critic + actor)
        trial.agent.update(batch)
    after = trial.ofenet.state_dict()
    for key, value in before.items():
        assert torch.equal(value, after[key]), key
    assert all(p.grad is None for p in trial.ofenet.parameters())
    moved = _agent_params(trial.agent)
    assert any(not torch.equal(changed[k], moved[k]) for k in changed if k.startswith("actor."))
    assert any(not torch.equal(changed[k], moved[k]) for k in changed if k.startswith("critic."))
    trial.close()


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_ofenet_update_leaves_every_agent_parameter_unchanged(algo):
    trial = Trial(tiny(algo=algo, steps=200, warmup_steps=100))
    for _ in range(100):
        trial._env_step()
    batch = trial.buffer.sample(32)
    before_agent = _agent_params(trial.agent)
    before_ofenet = copy.deepcopy(trial.ofenet.state_dict())
    trial.aux_learner.update(batch.obs, batch.act, aux_target("fsp", batch, trial.info.target_dim))
    after_agent = _agent_params(trial.agent)
    for key, value in before_agent.items():
        assert torch.equal(value, after_agent[key]), key
    assert any(not torch.equal(v, trial.ofenet.state_dict()[k]) for k, v in before_ofenet.items())
    trial.close()


def test_auxiliary_loss_decreases_on_a_fixed_batch():
    torch.manual_seed(0)
    net = OFENet(3, 1, 3, layers=2, units=10, cfg=OFENetConfig(lr=1e-3))
    learner = AuxLearner(net, OFENetConfig(lr=1e-3))
    obs, act = torch.randn(64, 3), torch.randn(64, 1)
    target = obs * 0.5 + act
    first = learner.update(obs, act, target)["aux/loss"]
    for _ in range(200):
        last = learner.update(obs, act, target)["aux/loss"]
    assert last < 0.2 * first


def test_the_auxiliary_loss_is_logged_beside_the_loss_of_predicting_the_mean():
    """aux/target_var is the MSE a prediction of the batch's mean target would have (the biased variance,
    averaged over dimensions; a combination's weighted sum, each part's too): aux/loss near it means OFENet
    learned nothing beyond the mean, as rwp would on a constant reward."""
    torch.manual_seed(0)
    obs, act = torch.randn(64, 3), torch.randn(64, 1)
    learner = AuxLearner(OFENet(3, 1, 3, layers=2, units=10, cfg=OFENetConfig()), OFENetConfig())
    target = torch.cat([obs[:, :2] * 3.0, torch.full((64, 1), -0.2)], dim=1)
    metrics = {k: float(v) for k, v in learner.update(obs, act, target).items()}  # 0-d tensors: read here
    assert metrics["aux/target_var"] == pytest.approx(target.var(dim=0, unbiased=False).mean().item())
    assert metrics["aux/target_var"] == pytest.approx((obs[:, :2] * 3).var(dim=0, unbiased=False).sum().item() / 3)
    constant = AuxLearner(OFENet(3, 1, 1, layers=2, units=10, cfg=OFENetConfig()), OFENetConfig(),
                          objective=parse_objective("rwp"), target_dim=3)
    constant_var = float(constant.update(obs, act, torch.full((64, 1), -0.2))["aux/target_var"])
    assert constant_var == pytest.approx(0.0, abs=1e-12)
    combo = AuxLearner(OFENet(3, 1, 4, layers=2, units=10, cfg=OFENetConfig()), OFENetConfig(),
                       objective=parse_objective("fsp+0.5*rwp"), target_dim=3)
    reward = torch.randn(64, 1)
    metrics = combo.update(obs, act, torch.cat([obs, reward], dim=1))
    fsp, rwp = obs.var(dim=0, unbiased=False).mean().item(), reward.var(unbiased=False).item()
    assert (metrics["aux/target_var/fsp"], metrics["aux/target_var/rwp"]) == (pytest.approx(fsp), pytest.approx(rwp))
    assert metrics["aux/target_var"] == pytest.approx(fsp + 0.5 * rwp)


@pytest.mark.parametrize("cfg", [OFENetConfig(), OFENetConfig(activation="relu"), OFENetConfig(activation="tanh"),
                                 OFENetConfig(batch_norm=False)], ids=["swish", "relu", "tanh", "no-batchnorm"])
def test_the_eval_mode_pass_on_folded_weights_equals_the_modules(cfg):
    """In eval mode each block is one addmm on its Linear with BatchNorm folded in (and, without
    autograd, writes into one preallocated tensor): the modules' features to float rounding, the
    same gradients to the input, none to a weight, and fp32 inside a bf16 autocast region too."""
    from workers.ofenet import run_stack

    torch.manual_seed(0)
    net = OFENet(17, 6, 17, layers=8, units=30, cfg=cfg)
    net.train()
    for _ in range(3):  # running statistics away from their initial values
        net(torch.randn(64, 17) * 3 + 1, torch.randn(64, 6))
    net.eval()
    x = torch.randn(32, 17)
    plain = net.phi_o(x.T)
    with torch.no_grad():
        fast = run_stack(net.phi_o, x.T)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            inside = run_stack(net.phi_o, x.T)
    assert not torch.equal(net.phi_o.folded()[0][0], net.phi_o[0].linear.weight) or not cfg.batch_norm
    assert fast.dtype == inside.dtype == torch.float32
    assert torch.allclose(fast, plain, atol=1e-5) and torch.equal(fast, inside)
    grads = []
    for run in (run_stack, lambda blocks, inputs: blocks(inputs)):  # with autograd: the concatenating pass
        leaf = x.clone().requires_grad_(True)
        features = run(net.phi_o, leaf.T)
        assert torch.allclose(features, plain, atol=1e-5)
        (features ** 2).sum().backward()
        grads.append(leaf.grad)
    assert torch.allclose(*grads, atol=1e-4, rtol=1e-5)
    net.zero_grad(set_to_none=True)
    run_stack(net.phi_o, x.T.requires_grad_(True)).sum().backward()
    assert all(p.grad is None for p in net.parameters())  # frozen: the folded weights are not OFENet's


def nan_filled_empty(monkeypatch) -> list[torch.Size]:
    """``torch.empty`` hands out tensors full of NaN, as uninitialised memory may hold after an
    earlier computation; returns the shapes it was asked for, so a test can check that the pass
    under test did allocate through it (and so tested something). Patched, not poisoned through
    glibc's allocator: which freed chunk malloc hands out next depends on the whole process's
    history, and in the full suite that made the poisoning itself fail now and then."""
    empty, shapes = torch.empty, []

    def filled(*size, **kwargs):
        out = empty(*size, **kwargs)
        shapes.append(out.shape)
        return out.fill_(float("nan"))

    monkeypatch.setattr(torch, "empty", filled)
    return shapes


@pytest.mark.parametrize(("obs", "act", "layers", "units"), [
    (3, 1, 2, 10),     # Pendulum-v1
    (11, 3, 6, 40),    # Hopper
    (17, 6, 8, 30),    # HalfCheetah
    (292, 17, 8, 30),  # Humanoid (Table 1's observation)
    (31, 4, 8, 30),    # FetchSlideDense
])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_feature_pass_never_computes_from_uninitialised_memory(obs, act, layers, units, precision,
                                                                   monkeypatch):
    """The preallocated feature pass equals the concatenating one when ``torch.empty`` hands out
    memory full of NaN: no block reads a row before it is written. In the batch-major layout
    this one replaced, each block's input was a strided column slice, and oneDNN's AMX bf16 matmul
    (amx_bf16 in /proc/cpuinfo: Sapphire Rapids and later) reads past each strided row whose width is
    not a multiple of 32 (issue #5717): with ``torch.empty`` this failed there for every shape here.
    Features-major, each input is a contiguous block of rows and ``torch.empty`` is safe; a pass that
    read an unwritten row would fail here on any CPU."""
    from workers.ofenet import run_stack

    torch.manual_seed(0)
    net = OFENet(obs, act, obs, layers=layers, units=units, cfg=OFENetConfig()).eval()
    x, a = torch.randn(256, obs), torch.rand(256, act) * 2 - 1
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        for blocks, inputs in ((net.phi_o, x.T), (net.phi_oa, torch.cat([net.phi_o(x.T), a.T]))):
            plain = blocks(inputs).float()
            with monkeypatch.context() as patch:
                shapes = nan_filled_empty(patch)
                fast = run_stack(blocks, inputs).float()
            assert plain.shape in shapes  # the pass's feature tensor came from the NaN-filled torch.empty
            assert torch.isfinite(fast).all(), f"non-finite features from the preallocated pass ({precision})"
            assert torch.allclose(fast, plain, atol=0.05, rtol=0.02), (fast - plain).abs().max()


def test_compiled_training_pass_matches_the_eager_one():
    """compile: true runs OFENet's training pass through inductor: the same losses and weights
    (to float tolerance: fused kernels round differently) as eager, update after update."""
    torch.manual_seed(0)
    eager_net = OFENet(17, 6, 17, layers=2, units=8, cfg=OFENetConfig())
    compiled_net = copy.deepcopy(eager_net)
    eager = AuxLearner(eager_net, OFENetConfig())
    compiled = AuxLearner(compiled_net, OFENetConfig(), compile=True)
    for _ in range(3):
        obs, act, target = torch.randn(64, 17), torch.randn(64, 6), torch.randn(64, 17)
        a = float(eager.update(obs, act, target)["aux/loss"])
        b = float(compiled.update(obs, act, target)["aux/loss"])
        assert b == pytest.approx(a, rel=1e-4)
    # Adam's first steps move each weight by about lr * sign(gradient): where a gradient is near zero,
    # rounding can flip its sign, so the weights agree to a few learning rates (3e-4), not to 1e-5.
    for p, q in zip(eager_net.parameters(), compiled_net.parameters(), strict=True):
        assert torch.allclose(p, q, atol=2e-3)
    assert compiled._compiled  # it did compile here (gcc is on this machine), no silent fallback


def test_ofenet_computes_in_fp32_inside_the_bf16_updates():
    """Its narrow layers cost more in bf16 than in fp32 (workers/ofenet.py OFENet._fp32): inside the
    updates' autocast OFENet returns exactly its fp32 features and prediction."""
    from workers.device import update_context

    torch.manual_seed(0)
    net = OFENet(17, 6, 17, layers=8, units=30, cfg=OFENetConfig()).eval()
    obs, act = torch.randn(64, 17), torch.rand(64, 6).bfloat16().float()  # actions the bf16 actor could output
    with torch.no_grad():
        plain = net.z_oa(net.z_o(obs), act), net(obs, act)
        with update_context("bf16", torch.device("cpu"))():
            inside = net.z_oa(net.z_o(obs), act.bfloat16()), net(obs, act)
    for a, b in zip(inside, plain, strict=True):
        assert a.dtype == torch.float32
        assert torch.equal(a, b)
