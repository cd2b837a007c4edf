"""OFENet (Ota et al., ICML 2020) as used by the paper (Sect. 4.1, Fig. 3).

Part 1 maps o_t to z_o, part 2 maps (z_o, a_t) to z_oa; both stack MLP-DenseNet blocks
(Linear -> BatchNorm -> swish, then concatenated with the block's input), so the
representation always contains o_t and a_t raw. A linear head predicts the auxiliary target
from z_oa. ``IdentityFeatures`` is the ``none`` baseline with the same interface.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from workers.hyperparams import OFENetConfig
from workers.nets import adam, backward
from workers.records import AUX_LOSS, AUX_TARGET_VAR
from workers.replay import Batch

if TYPE_CHECKING:
    from workers.auxiliary import Objective

log = logging.getLogger(__name__)


class Activation(NamedTuple):
    """A block activation: the module the training pass runs, the function and the in-place form the
    eval pass runs (``run_stack``), one entry per ``OFENetConfig.activation``."""

    module: type[nn.Module]
    function: Callable[[torch.Tensor], torch.Tensor]
    in_place: Callable[[torch.Tensor], torch.Tensor]


ACTIVATIONS: dict[str, Activation] = {
    "swish": Activation(nn.SiLU, F.silu, lambda x: F.silu(x, inplace=True)),
    "relu": Activation(nn.ReLU, torch.relu, torch.relu_),
    "tanh": Activation(nn.Tanh, torch.tanh, torch.tanh_),
}


class DenseBlock(nn.Module):
    """One MLP-DenseNet block on features-major input: ``x`` is (features, batch), and the block
    returns ``[act(norm(linear(x))); x]``, its new features stacked above its input."""

    def __init__(self, in_dim: int, units: int, cfg: OFENetConfig):
        super().__init__()
        self.linear = nn.Linear(in_dim, units)
        self.norm = nn.BatchNorm1d(units, momentum=cfg.bn_momentum, eps=cfg.bn_eps) if cfg.batch_norm else nn.Identity()
        self.act = ACTIVATIONS[cfg.activation].module()

    def new_features(self, x: torch.Tensor) -> torch.Tensor:
        pre = torch.addmm(self.linear.bias.unsqueeze(1), self.linear.weight, x)  # (units, batch)
        # BatchNorm1d's (N, C, L) form with N = 1: statistics per unit over the batch, as on (batch, units)
        return self.act(self.norm(pre.unsqueeze(0)).squeeze(0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.new_features(x), x], dim=0)


class DenseStack(nn.Sequential):
    """``layers`` DenseNet blocks, each reading every feature below it (the blocks of one OFENet part)."""

    def __init__(self, in_dim: int, layers: int, units: int, cfg: OFENetConfig):
        super().__init__(*(DenseBlock(in_dim + i * units, units, cfg) for i in range(layers)))
        self.activation = ACTIVATIONS[cfg.activation]

    @torch.no_grad()
    def folded(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Each block's Linear with its eval-mode BatchNorm folded in: ``W' = s W`` and
        ``b' = s (b - mean) + beta`` with ``s = gamma / sqrt(var + eps)``, so that one ``addmm``
        computes what Linear, BatchNorm and their reshapes did in five calls. Folded anew on every
        pass (a handful of ``_foreach`` calls for all blocks), so they can never be stale: a cache
        would need to see every change to the weights and running statistics, and neither fused
        Adam nor BatchNorm's update of its statistics bumps a tensor's version counter."""
        weights = [block.linear.weight.detach() for block in self]  # no BatchNorm: the weights themselves
        biases = [block.linear.bias.detach() for block in self]
        norms = [block.norm for block in self]
        if isinstance(norms[0], nn.BatchNorm1d):
            variance = torch._foreach_add([norm.running_var for norm in norms], norms[0].eps)
            scale = torch._foreach_mul(torch._foreach_rsqrt(variance), [norm.weight for norm in norms])
            weights = torch._foreach_mul(weights, [s.unsqueeze(1) for s in scale])
            centred = torch._foreach_sub(biases, [norm.running_mean for norm in norms])
            biases = torch._foreach_add(torch._foreach_mul(centred, scale), [norm.bias for norm in norms])
        return weights, [bias.unsqueeze(1) for bias in biases]


def run_stack(blocks: DenseStack, *inputs: torch.Tensor) -> torch.Tensor:
    """The blocks' output [out_L; ...; out_1; x] for the input ``x``, the ``inputs`` stacked
    (each of shape (features, batch)).

    OFENet computes features-major (its methods transpose at the boundary; a matmul reads either
    layout at no cost). In that layout each block's input, the features below it, is one
    contiguous piece of memory, and so is its output and every gradient autograd hands a block:
    the elementwise kernels and their backwards take their contiguous fast paths (``silu_backward``
    on the batch-major concatenation's column slices took 30 us per block, on contiguous rows 9 us),
    and no matmul reads a strided slice (the AMX bf16 kernels of oneDNN #5717 read past the end of
    each strided row: NaN from uninitialised memory in the batch-major layout this replaced).

    In training mode (OFENet's own update) the modules run: BatchNorm on batch statistics, with
    autograd to every weight. In eval mode, where OFENet is frozen (the agent's feature passes and
    its loss through z_oa, acting, evaluation), each block is one ``addmm`` on its folded weights
    (``DenseStack.folded``) and its activation: gradients still reach the input, never a weight.
    Without autograd every block writes its rows once into one preallocated tensor, bottom to top,
    instead of copying all earlier features again in a ``torch.cat`` per block (O(layers^2)
    copies): the matmul writes them (``out=``) and the activation runs in place. The rows above a
    block's input are never read, so the tensor is not initialised (tests/test_ofenet.py fills it with NaN
    to prove it). With autograd the blocks concatenate: writing into a tensor that
    earlier blocks saved for backward is not allowed.
    """
    if blocks.training or not len(blocks):
        return blocks(_stacked(inputs))
    weights, biases = blocks.folded()
    if torch.is_grad_enabled():
        x, act = _stacked(inputs), blocks.activation.function
        for weight, bias in zip(weights, biases, strict=True):
            x = torch.cat([act(torch.addmm(bias, weight, x)), x])
        return x
    act_, units = blocks.activation.in_place, weights[0].shape[0]
    start = width = sum(piece.shape[0] for piece in inputs) + len(blocks) * units
    z = torch.empty(width, inputs[0].shape[1], dtype=weights[0].dtype, device=inputs[0].device)
    for piece in reversed(inputs):  # each written where it goes, not concatenated first
        z[start - piece.shape[0]:start] = piece
        start -= piece.shape[0]
    for weight, bias in zip(weights, biases, strict=True):
        act_(torch.addmm(bias, weight, z[start:], out=z[start - units:start]))
        start -= units
    return z


def _stacked(inputs: tuple[torch.Tensor, ...]) -> torch.Tensor:
    return inputs[0] if len(inputs) == 1 else torch.cat(inputs)


class OFENet(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, target_size: int, *, layers: int, units: int,
                 cfg: OFENetConfig):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.z_o_dim = obs_dim + layers * units
        self.z_oa_dim = self.z_o_dim + act_dim + layers * units
        self.phi_o = DenseStack(obs_dim, layers, units, cfg)
        self.phi_oa = DenseStack(self.z_o_dim + act_dim, layers, units, cfg)
        self.head = nn.Linear(self.z_oa_dim, target_size)

    # OFENet computes in fp32 even inside the updates' bf16 autocast; bf16 is for the agent's 256-wide
    # networks. Its layers are narrow (30 units, a 17-wide head), where a bf16 matmul is no faster
    # than an fp32 one (256 x 17 x 30: 52 us in bf16, 12 us in fp32 on an Intel Xeon with AMX; in a
    # trial it is speed-neutral, benchmarks/results/levers.txt), and its strided feature slices stay
    # off the AMX bf16 kernels that read past each row (oneDNN #5717, see run_stack): exact fp32
    # features at no cost.
    def _fp32(self) -> contextlib.AbstractContextManager:
        return torch.autocast(self.head.weight.device.type, enabled=False)

    # z_o, z_oa: (batch, features) in and out; the results are transposed views of features-major
    # tensors (run_stack), which the next z_oa, the head and the agents' Linear layers read as they are.
    def z_o(self, obs: torch.Tensor) -> torch.Tensor:
        with self._fp32():
            return run_stack(self.phi_o, obs.float().T).T

    def z_oa(self, z_o: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        with self._fp32():
            return run_stack(self.phi_oa, z_o.float().T, act.float().T).T

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        with self._fp32():
            return self.head(self.z_oa(self.z_o(obs), act))


class Features:
    """What the agent sees: z_o for the actor, z_oa for the critics.

    Inside ``agent_view()`` OFENet is frozen, while gradients still flow to the action input
    (the actor's loss goes through z_oa(z_o, pi(z_o))). The ``none`` baseline passes raw inputs.
    """

    def __init__(self, ofenet: OFENet | None, obs_dim: int, act_dim: int):
        self.net = ofenet
        self.obs_dim = ofenet.z_o_dim if ofenet else obs_dim
        self.obs_act_dim = ofenet.z_oa_dim if ofenet else obs_dim + act_dim

    @contextlib.contextmanager
    def agent_view(self) -> Iterator[None]:
        """BatchNorm on running statistics while the agent reads features.

        OFENet rests in eval mode: only ``AuxLearner.update`` switches it to training mode, and
        back, so this costs nothing on the per-step path (no module-tree walk per call). No OFENet
        parameter can change here: agents compute features under ``no_grad`` or call
        ``backward(inputs=<their own parameters>)``, so autograd never computes an OFENet weight
        gradient (cheaper than toggling ``requires_grad`` twice per step).
        """
        if self.net is not None and self.net.training:
            self.net.eval()
        yield

    def z_o(self, obs: torch.Tensor) -> torch.Tensor:
        return obs if self.net is None else self.net.z_o(obs)

    def z_oa(self, z_o: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        if self.net is None:
            return torch.cat([z_o, act], dim=-1)
        return self.net.z_oa(z_o, act)

    def z_o_pair(self, obs: torch.Tensor, next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(z_o, z_next, both) of a batch's observations and next observations in one pass: exact, as
        BatchNorm is in eval mode here. ``both`` is what ``z_oa_pair`` reads them from."""
        both = self.z_o(torch.cat([obs, next_obs]))
        return (*both.split(obs.shape[0]), both)

    def z_oa_pair(self, both: torch.Tensor, act: torch.Tensor, next_act: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_oa, z_oa_next) in one pass, from ``z_o_pair``'s ``both``."""
        return self.z_oa(both, torch.cat([act, next_act])).split(act.shape[0])


class AuxLearner:
    """Trains OFENet on its auxiliary loss (MSE between prediction and target).

    With ``compile`` the training pass (forward and, through AOTAutograd, backward) runs as one
    inductor graph: OFENet's 16 small blocks are dispatch-bound, the fusion pays (README
    "Benchmarks"). Where compiling fails (no C compiler, an unsupported platform) the first update
    says so once and the learner goes on eager.
    """

    def __init__(self, ofenet: OFENet, cfg: OFENetConfig, *, objective: Objective | None = None,
                 target_dim: int = 0, compile: bool = False):
        self.net = ofenet.eval()
        self.objective, self.target_dim = objective, target_dim
        self.optimizer = adam(ofenet.parameters(), lr=cfg.lr)
        self._forward = torch.compile(ofenet.forward, dynamic=False) if compile else ofenet.forward
        self._compiled = compile

    def _predict(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        if not self._compiled:
            return self._forward(obs, act)
        try:
            return self._forward(obs, act)
        except Exception as err:  # the compiler is not usable here: stay correct, lose only speed
            log.warning("compile: torch.compile of OFENet failed (%s); training it eagerly", type(err).__name__)
            self._forward, self._compiled = self.net.forward, False
            return self._forward(obs, act)

    def learn(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One auxiliary step on a sampled batch: its objective's target for the batch, then ``update``."""
        return self.update(batch.obs, batch.act, self.objective.target(batch, self.target_dim))

    def update(self, obs: torch.Tensor, act: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        """One auxiliary step with batch statistics (training-mode BatchNorm), then back to eval mode."""
        self.net.train()
        prediction = self._predict(obs, act)
        if self.objective is None:
            loss, parts = F.mse_loss(prediction, target), {}
        else:  # one task: its MSE; a combination: the weighted sum of each part's MSE
            loss, parts = self.objective.loss(prediction, target, self.target_dim)
        self.optimizer.zero_grad(set_to_none=True)
        backward(loss)
        self.optimizer.step()
        self.net.eval()
        with torch.no_grad():  # the loss of predicting the batch's mean: what aux/loss is read against
            if self.objective is None:
                spread, spreads = target.var(dim=0, unbiased=False).mean(), {}
            else:
                spread, spreads = self.objective.mean_loss(target, self.target_dim)
        return {AUX_LOSS: loss.detach(), **{f"{AUX_LOSS}/{name}": part.detach() for name, part in parts.items()},
                AUX_TARGET_VAR: spread, **{f"{AUX_TARGET_VAR}/{name}": v for name, v in spreads.items()}}

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
