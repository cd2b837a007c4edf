"""Auxiliary tasks (paper Sect. 3) as a registry: what OFENet predicts from (o_t, a_t), and weighted
combinations of them (Sect. 2), e.g. ``fsp+0.5*rwp``.

``none`` is the baseline: no OFENet, the agent sees raw observations. A task is an ``AuxTask`` in
``TASKS`` (its name, its head width for an environment, its target from a batch, its colour in the
figures, what its target needs beyond the batch: ``needs``, e.g. ``NextObs(3)``); a plugin registers
more with ``register_task`` (workers/plugins.py); ``REFUSED_TASKS`` holds the paper's reasons why two
others cannot work with OFENet. An ``Objective`` is what a trial trains OFENet on: one task, or a
weighted sum of tasks whose loss is the weighted sum of each part's own mean-squared error (so a
17-dim target does not outweigh a 1-dim one by its width). ``canonical`` gives every combination one
spelling (parts in alphabetical order, weight 1 left out), the one used in tags, params, trial keys and
run names.

The registry and the names import no torch (a spec is read without it: workers/hyperparams.py); torch is
imported where a target or a loss is computed.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from workers.registry import BUILT_IN, check_new_name, defined_here, origin

if TYPE_CHECKING:
    import torch

    from workers.replay import Batch, Need

BASELINE = "none"


@dataclass(frozen=True)
class AuxTask:
    name: str
    description: str
    width: Callable[[int], int]
    """Its prediction's width, given the env's predicted observation slice (``target_dim``)."""
    target: Callable[[Batch, int], torch.Tensor]
    """Its target for each transition of a batch (the batch, ``target_dim``): a (batch, width) tensor."""
    color: str | None = None
    """Its line and marker colour in the report's figures (None: one of COMBINATION_COLORS, stable per name)."""
    needs: tuple[Need, ...] = ()
    """What its target reads beyond the batch's own fields, put into ``batch.extras`` by the replay buffer: every
    kind is in workers.replay.NEEDS (the next k observations, rewards, actions or terminal flags, a k-step
    discounted return), each HER-relabelled where it depends on the goal."""
    origin: str = BUILT_IN
    """The module that registered it (set by register_task): auxrl, or a plugin's."""
    loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None
    """Its loss of OFENet's prediction against its target, both (batch, width), as a 0-d tensor (None: the mean
    squared error, the paper's). A classification or contrastive task brings its own (examples/reward_bins.py)."""
    constant: Callable[[torch.Tensor], torch.Tensor] | None = None
    """With its own ``loss``: the best prediction that ignores the input, for a batch of targets, (1, width) or
    (batch, width) (None: the batch's mean target). Its loss is the yardstick ``aux/target_var`` (for
    cross-entropy on logits: the log of the classes' frequencies, whose loss is their entropy)."""


TASKS: dict[str, AuxTask] = {}


def register_task(task: AuxTask) -> AuxTask:
    """Add a task to the registry: from then on specs, flags, trials, scoring and the report take it."""
    reserved = {BASELINE: "it is the baseline (no OFENet)", **{name: f"it is refused: {why}" for name, why in
                                                              REFUSED_TASKS.items()}}
    check_new_name("auxiliary task", task.name, TASKS, reserved)
    defined_here("auxiliary task", task.name)
    TASKS[task.name] = dataclasses.replace(task, origin=origin())
    return TASKS[task.name]


# Sect. 3 gives the reason each of these cannot work with OFENet feeding an actor-critic agent.
REFUSED_TASKS: dict[str, str] = {
    "sr": "state reconstruction is meaningless with OFENet: its DenseNet concatenation already "
    "puts o_t (and a_t) raw into the representation, so reconstruction only learns to copy them "
    "(paper Sect. 3)",
    "inv": "the inverse dynamics task puts o_{t+1} into the critic's input, so the critic's gradient "
    "would have to pass through the (non-differentiable) environment to reach the actor "
    "(paper Sect. 3, Fig. 2)",
}

register_task(AuxTask("rwp", "reward prediction: r_t", lambda target_dim: 1,
                      lambda batch, target_dim: batch.rew.unsqueeze(-1), "#d62728"))
register_task(AuxTask("fsp", "forward state prediction: o_{t+1}", lambda target_dim: target_dim,
                      lambda batch, target_dim: batch.next_obs[:, :target_dim], "#1f77b4"))
register_task(AuxTask("fsdp", "forward state difference prediction: o_{t+1} - o_t", lambda target_dim: target_dim,
                      lambda batch, target_dim: batch.next_obs[:, :target_dim] - batch.obs[:, :target_dim],
                      "#2ca02c"))

BASELINE_COLOR = "#444444"
COMBINATION_COLORS = ("#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#ff7f0e")
_PART = re.compile(r"(?:(?P<weight>[^*+]+)\*)?(?P<name>[^*+]+)")


class AuxTaskError(ValueError):
    pass


@dataclass(frozen=True)
class Objective:
    """What OFENet is trained on: (task, weight) parts, one or more."""

    parts: tuple[tuple[AuxTask, float], ...]

    @property
    def name(self) -> str:
        """The canonical spelling: ``fsp``, ``fsp+rwp``, ``fsp+0.5*rwp``."""
        return "+".join(task.name if weight == 1 else f"{weight:g}*{task.name}" for task, weight in self.parts)

    @property
    def combined(self) -> bool:
        return len(self.parts) > 1

    @property
    def needs(self) -> tuple[Need, ...]:
        """What the parts' targets read beyond the batch (each once)."""
        return tuple(dict.fromkeys(need for task, _ in self.parts for need in task.needs))

    def width(self, target_dim: int) -> int:
        """Width of OFENet's head: the parts' predictions side by side."""
        return sum(task.width(target_dim) for task, _ in self.parts)

    def target(self, batch: Batch, target_dim: int) -> torch.Tensor:
        targets = [task.target(batch, target_dim) for task, _ in self.parts]
        if len(targets) == 1:
            return targets[0]
        import torch

        return torch.cat(targets, dim=-1)

    def loss(self, prediction: torch.Tensor, target: torch.Tensor, target_dim: int
             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The weighted sum of each part's mean-squared error, and each part's (for a combination)."""
        if not self.combined:
            return part_loss(self.parts[0][0], prediction, target), {}
        parts, total, start = {}, 0.0, 0
        for task, weight in self.parts:
            width = task.width(target_dim)
            parts[task.name] = part_loss(task, prediction[:, start:start + width], target[:, start:start + width])
            total = total + weight * parts[task.name]
            start += width
        return total, parts


    def mean_loss(self, target: torch.Tensor, target_dim: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """What ``loss`` would be for a prediction of the batch's mean target (each dimension's variance,
        weighted and averaged as ``loss`` is), and each part's for a combination: the yardstick of the
        auxiliary loss (loss / mean_loss near 1: OFENet predicts nothing beyond the mean, as rwp would on a
        constant reward; near 0: it predicts the target)."""
        if not self.combined:
            return constant_loss(self.parts[0][0], target), {}
        parts, total, start = {}, 0.0, 0
        for task, weight in self.parts:
            width = task.width(target_dim)
            parts[task.name] = constant_loss(task, target[:, start:start + width])
            total = total + weight * parts[task.name]
            start += width
        return total, parts


def part_loss(task: AuxTask, prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """One task's loss: its own, else the mean squared error."""
    if task.loss is not None:
        return task.loss(prediction, target)
    from torch.nn import functional as F

    return F.mse_loss(prediction, target)


def constant_loss(task: AuxTask, target: torch.Tensor) -> torch.Tensor:
    """One task's loss for the best prediction that ignores the input: for the mean squared error (the batch's mean
    target), the target's variance per dimension, averaged; for a task's own loss, that loss of its ``constant``."""
    if task.loss is None:
        return target.var(dim=0, unbiased=False).mean()
    best = task.constant(target) if task.constant is not None else target.mean(dim=0, keepdim=True)
    return task.loss(best.expand_as(target), target)


def parse_objective(spelling: str) -> Objective:
    """``fsp``, ``fsp+rwp`` or ``fsp+0.5*rwp`` (any order, spaces allowed) as an Objective; a bad part
    (refused, unknown, repeated, ``none``, a weight that is not a positive number) is refused in one line."""
    text = spelling.replace(" ", "")
    if not text:
        raise AuxTaskError("an empty auxiliary task")
    parts: dict[str, float] = {}
    for piece in text.split("+"):
        match = _PART.fullmatch(piece)
        if match is None:
            raise AuxTaskError(f"auxiliary task {spelling!r}: cannot read the part {piece!r} (write task or "
                               "weight*task, e.g. fsp+0.5*rwp)")
        name, weight = match["name"], match["weight"]
        if name == BASELINE:
            raise AuxTaskError(f"auxiliary task {spelling!r}: 'none' (the baseline, no OFENet) cannot be part of a "
                               "combination")
        if name in REFUSED_TASKS:
            raise AuxTaskError(f"auxiliary task {name!r} is refused: {REFUSED_TASKS[name]}")
        if name not in TASKS:
            raise AuxTaskError(f"unknown auxiliary task {name!r}; choose one of {', '.join(task_names())}, or a "
                               "weighted combination such as fsp+0.5*rwp")
        if name in parts:
            raise AuxTaskError(f"auxiliary task {spelling!r}: {name} is given twice")
        try:
            value = 1.0 if weight is None else float(weight)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            raise AuxTaskError(f"auxiliary task {spelling!r}: the weight of {name} must be a positive number, "
                               f"not {weight!r}")
        parts[name] = value
    return Objective(tuple((TASKS[name], parts[name]) for name in sorted(parts)))


def task_names() -> tuple[str, ...]:
    """The baseline and every registered task, in the registry's order."""
    return (BASELINE, *TASKS)


def canonical(spelling: str) -> str:
    """The one spelling of a task or combination (``rwp+fsp`` -> ``fsp+rwp``); ``none`` stays ``none``."""
    return BASELINE if spelling.strip() == BASELINE else parse_objective(spelling).name


def check_task(task: str) -> str:
    """``task`` in its canonical spelling, or an AuxTaskError that names the bad part."""
    return canonical(task)


def order(names: Iterable[str]) -> list[str]:
    """Tasks as the report lists them: the baseline, the registry's tasks, then combinations by name."""
    singles = {name: i for i, name in enumerate(task_names())}
    return sorted(set(names), key=lambda name: (name not in singles, singles.get(name, 0), name))


def color(name: str) -> str:
    """A task's colour in the figures (combinations get one of their own, stable per name)."""
    if name == BASELINE:
        return BASELINE_COLOR
    if name in TASKS and TASKS[name].color:
        return TASKS[name].color
    return COMBINATION_COLORS[sum(map(ord, name)) % len(COMBINATION_COLORS)]


def target_size(task: str, target_dim: int) -> int:
    """Width of OFENet's prediction head for ``task`` (a task or combination)."""
    return parse_objective(task).width(target_dim)


def aux_target(task: str, batch: Batch, target_dim: int) -> torch.Tensor:
    """The prediction target of ``task`` for each transition of ``batch``."""
    return parse_objective(task).target(batch, target_dim)


PROBE_BATCH = 8


def probe_batch(obs_dim: int, act_dim: int, size: int, needs: tuple[Need, ...] = (),
                device: torch.device | str = "cpu") -> Batch:
    """A batch sampled from a real replay buffer of random transitions (standard normal observations and
    rewards, uniform actions in [-1, 1], episodes of 5 steps), with what ``needs`` asks for in its extras: what
    a target check and the precision self-check (workers.device) compute on. Deterministic."""
    import numpy as np

    from workers.replay import ReplayBuffer

    rng = np.random.default_rng(0)
    capacity = max(64, size)
    buffer = ReplayBuffer(obs_dim, act_dim, capacity, seed=0, device=device, needs=needs)
    obs = rng.standard_normal(obs_dim).astype(np.float32)
    for step in range(capacity):
        nxt = rng.standard_normal(obs_dim).astype(np.float32)
        buffer.add(obs, rng.uniform(-1, 1, act_dim).astype(np.float32), float(rng.standard_normal()), nxt,
                   False, step % 5 == 4)
        obs = rng.standard_normal(obs_dim).astype(np.float32) if step % 5 == 4 else nxt
    return buffer.sample(size)


def _said(err: BaseException) -> str:
    """An exception as one short line: its type and its message's first line."""
    return f"{type(err).__name__}: {(str(err).splitlines() or [''])[0][:200]}"


def check_objective(objective: Objective, obs_dim: int, act_dim: int, target_dim: int, where: str = "",
                    batch_size: int = PROBE_BATCH, device: torch.device | str = "cpu") -> None:
    """Each part's target computed on probe batches (``probe_batch``, with what the parts need) of the trial's
    own batch size and of another (so a size written into the target cannot pass), on the trial's device: a
    floating tensor of the batch's dtype and device, of shape (batch, width), holding finite numbers; else a
    ValueError naming the task and the plugin that registered it. Run before any trial trains."""
    import torch

    sizes = sorted({batch_size, PROBE_BATCH if batch_size != PROBE_BATCH else PROBE_BATCH + 1})
    batches = [probe_batch(obs_dim, act_dim, size, objective.needs, device=device) for size in sizes]
    for task, _ in objective.parts:
        who = f"auxiliary task {task.name}" + ("" if task.origin == BUILT_IN else f" (plugin {task.origin})")
        for size, batch in zip(sizes, batches, strict=True):
            try:
                target, width = task.target(batch, target_dim), task.width(target_dim)
            except Exception as err:
                raise ValueError(f"{where}{who}: its target failed on a sampled batch of {size}: "
                                 f"{_said(err)}") from None
            if not isinstance(target, torch.Tensor):
                raise ValueError(f"{where}{who}: its target is a {type(target).__name__}, not a torch tensor")
            if tuple(target.shape) != (size, width):
                raise ValueError(f"{where}{who}: its target has shape {tuple(target.shape)} for a batch of "
                                 f"{size}, not ({size}, {width}) (batch, its width({target_dim}))")
            if target.dtype != batch.obs.dtype:
                raise ValueError(f"{where}{who}: its target is {str(target.dtype).removeprefix('torch.')}, not "
                                 f"the batch's {str(batch.obs.dtype).removeprefix('torch.')} (compute it from the "
                                 "batch's tensors, or .to(batch.obs.dtype))")
            if target.device != batch.obs.device:
                raise ValueError(f"{where}{who}: its target is on {target.device}, not the batch's device "
                                 f"{batch.obs.device} (compute it from the batch's tensors)")
            if not torch.isfinite(target).all():
                raise ValueError(f"{where}{who}: its target holds NaN or infinite values on a batch of finite "
                                 "transitions")
            if task.loss is not None:
                try:
                    loss = part_loss(task, torch.zeros_like(target), target)
                except Exception as err:
                    raise ValueError(f"{where}{who}: its loss failed on a sampled batch of {size}: "
                                     f"{_said(err)}") from None
                if not isinstance(loss, torch.Tensor) or loss.dim() != 0:
                    shape = tuple(loss.shape) if isinstance(loss, torch.Tensor) else type(loss).__name__
                    raise ValueError(f"{where}{who}: its loss must be a 0-d tensor (a mean over the batch), not "
                                     f"{shape}")
                if not torch.isfinite(loss):
                    raise ValueError(f"{where}{who}: its loss is {loss.item()} on a batch of finite transitions")
