"""The agents' optimiser under bf16 autocast."""

from __future__ import annotations

import torch
from torch import nn

from workers.device import update_context
from workers.nets import adam


def test_a_weight_changed_by_a_step_is_read_at_its_new_value_in_the_same_bf16_region():
    """Autocast caches one bf16 copy of each trainable weight per autocast region; a training step
    that updates the critic and then computes the actor's loss through it (or trains OFENet, then
    reads features from it) must see the updated weights, as in fp32."""
    torch.manual_seed(0)
    net, x = nn.Linear(8, 4), torch.randn(16, 8)
    optimizer = adam(net.parameters(), lr=0.1)
    with update_context("bf16", torch.device("cpu"))():
        before = net(x)
        before.float().square().mean().backward()
        optimizer.step()
        after = net(x)
    with update_context("bf16", torch.device("cpu"))():
        fresh = net(x)
    assert not torch.equal(after, before)
    assert torch.equal(after, fresh)


def test_an_ofenet_update_inside_the_bf16_region_computes_its_fp32_gradients_in_fp32():
    """OFENet's forward is fp32 inside the updates' bf16 autocast (OFENet._fp32), and so is its
    backward: one update inside the region leaves exactly the weights one outside does. The autograd
    engine runs a backward under the autocast state of its caller, so with a plain ``loss.backward()``
    in the region its gradient matmuls were recast to bf16 and the weights differed (workers/nets.backward)."""
    import copy

    from workers.ofenet import AuxLearner, OFENet, OFENetConfig

    torch.manual_seed(0)
    cfg = OFENetConfig()
    inside_net = OFENet(17, 6, 17, layers=4, units=30, cfg=cfg)
    outside_net = copy.deepcopy(inside_net)
    inside, outside = AuxLearner(inside_net, cfg), AuxLearner(outside_net, cfg)
    obs, act = torch.randn(256, 17), torch.rand(256, 6) * 2 - 1
    for _ in range(3):
        with update_context("bf16", torch.device("cpu"))():
            got = inside.update(obs, act, obs * 0.5)
        want = outside.update(obs, act, obs * 0.5)
        assert got == want
    for (name, p), q in zip(inside_net.named_parameters(), outside_net.parameters(), strict=True):
        assert torch.equal(p, q), name
