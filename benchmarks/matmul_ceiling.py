"""A training step's matmul floor on this machine: every matmul of one step, timed alone.

For a trial config (speed_config's: seed 0, 1 torch thread, after a random warm-up), one training
step is recorded as the trial runs it (the actor's act for the env step, OFENet's update, the agent's
update, inside the trial's update context: the precision it would use) with a TorchDispatchMode that
sees every ``mm``, ``addmm``, ``bmm`` and ``baddbmm`` the forward and backward passes dispatch, with
their operands' shapes, strides and dtypes. Over ``--record-steps`` consecutive steps (TD3 updates its
actor every other step), each distinct matmul is then timed alone on operands of the same layout (the
median of ``--rounds`` rounds of ``--repeats`` calls), and the step's **floor** is the sum of count x
time: no step of this config can be faster on this machine in this precision, so its **ceiling** is
1000 / floor steps/s. The measured rate (the trial's own loop, phase by phase) is read against it, and
each phase's time beyond its matmuls is where the rest goes.

``--seeds 2 4 8``: each matmul also timed as K independent ones batched along a leading axis (``bmm``),
the cost of one step of K seeds at once against K steps: ~K says compute-bound, well under K says a
step is dispatch-bound (what batching seeds would win).

    .venv/bin/python benchmarks/matmul_ceiling.py --algo td3 --aux fsp
    .venv/bin/python benchmarks/matmul_ceiling.py --algo sac --aux fsp --seeds 2 4 8
    .venv/bin/python benchmarks/matmul_ceiling.py --algo td3 --aux fsp --json   # one JSON line (throughput.py)
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections import Counter
from dataclasses import dataclass

import torch
from speed_config import ENV, WARMUP, speed_config
from torch.utils._python_dispatch import TorchDispatchMode

from workers.device import machine
from workers.trial import Trial

aten = torch.ops.aten
MATMULS = {aten.mm.default: "mm", aten.addmm.default: "addmm", aten.bmm.default: "bmm",
           aten.baddbmm.default: "baddbmm"}
PHASES = ("act", "OFENet update", "agent update")


@dataclass(frozen=True)
class Operand:
    shape: tuple[int, ...]
    stride: tuple[int, ...]
    dtype: torch.dtype

    @classmethod
    def of(cls, t: torch.Tensor) -> Operand:
        return cls(tuple(t.shape), tuple(t.stride()), t.dtype)

    def make(self, leading: int = 0) -> torch.Tensor:
        """A tensor of this layout (with ``leading``: K of them stacked on a new first axis)."""
        if leading:
            return torch.randn(leading, *self.shape).to(self.dtype).contiguous()
        out = torch.empty_strided(self.shape, self.stride, dtype=self.dtype)
        out.copy_(torch.randn(self.shape))
        return out


@dataclass(frozen=True)
class Matmul:
    phase: str
    op: str
    operands: tuple[Operand, ...]

    @property
    def mkn(self) -> tuple[int, int, int, int]:
        """(batch, m, k, n) of the product."""
        a, b = self.operands[-2:]
        if self.op in ("bmm", "baddbmm"):
            return a.shape[0], a.shape[1], a.shape[2], b.shape[2]
        return 1, a.shape[0], a.shape[1], b.shape[1]

    @property
    def flops(self) -> int:
        batch, m, k, n = self.mkn
        return 2 * batch * m * k * n

    @property
    def layout(self) -> str:
        """Which operands are transposed (a column-major stride), e.g. ``NT``."""
        return "".join("T" if o.stride[-2] == 1 and o.shape[-1] > 1 else "N" for o in self.operands[-2:])

    def call(self, operands: list[torch.Tensor]) -> torch.Tensor:
        return getattr(torch, self.op)(*operands)


class Recorder(TorchDispatchMode):
    """Counts every matmul dispatched while it is active, under the phase set on it, and keeps their order."""

    def __init__(self):
        super().__init__()
        self.phase = ""
        self.counts: Counter[Matmul] = Counter()
        self.order: list[Matmul] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in MATMULS:
            operands = tuple(Operand.of(a) for a in args[:3] if isinstance(a, torch.Tensor))
            mm = Matmul(self.phase, MATMULS[func], operands)
            self.counts[mm] += 1
            self.order.append(mm)
        return func(*args, **(kwargs or {}))


def train_step(trial: Trial, recorder: Recorder | None = None) -> tuple[float, float, float]:
    """One env step and one training step as Trial._train_step runs them; the wall time of each phase.
    With a recorder, each phase's matmuls are counted under its name."""
    def phase(name: str) -> None:
        if recorder is not None:
            recorder.phase = name

    t0 = time.perf_counter()
    phase("act")
    trial._env_step()
    trial.step += 1
    t1 = time.perf_counter()
    aux_batch = trial.buffer.sample(trial.cfg.batch) if trial.aux_learner is not None else None
    agent_batch = trial.buffer.sample(trial.cfg.batch) if trial._agent_draws_own_batch else aux_batch
    with trial._update_context():
        if aux_batch is not None:
            phase("OFENet update")
            trial.aux_learner.learn(aux_batch)
        t2 = time.perf_counter()
        phase("agent update")
        trial.agent.update(agent_batch)
    t3 = time.perf_counter()
    return t1 - t0, t2 - t1, t3 - t2


def time_alone(mm: Matmul, rounds: int, repeats: int, leading: int = 0) -> float:
    """Median seconds of one call of ``mm`` on operands of its layout (``leading``: K batched, as bmm)."""
    if leading:
        _, m, k, n = mm.mkn
        a = torch.randn(leading, m, k).to(mm.operands[-2].dtype)
        b = torch.randn(leading, k, n).to(mm.operands[-1].dtype)
        if mm.op in ("addmm", "baddbmm"):
            bias = torch.randn(leading, 1, n).to(mm.operands[0].dtype)
            call = lambda: torch.baddbmm(bias, a, b)  # noqa: E731
        else:
            call = lambda: torch.bmm(a, b)  # noqa: E731
    else:
        operands = [o.make() for o in mm.operands]
        call = lambda: mm.call(operands)  # noqa: E731
    call()
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeats):
            call()
        times.append((time.perf_counter() - start) / repeats)
    return statistics.median(times)


def time_in_sequence(order: list[Matmul], steps: int, rounds: int) -> float:
    """Median seconds per step of the recorded matmuls replayed in their order, each on operands of its own
    (a step's working set, as the step has it: not the one hot pair a matmul timed alone reuses)."""
    operands = [[o.make() for o in mm.operands] for mm in order]
    calls = [(mm, ops) for mm, ops in zip(order, operands, strict=True)]
    for mm, ops in calls:
        mm.call(ops)
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        for mm, ops in calls:
            mm.call(ops)
        times.append(time.perf_counter() - start)
    return statistics.median(times) / steps


def ceiling(env: str, algo: str, aux: str, *, precision: str | None = None, threads: int = 1, record_steps: int = 4,
            measure_steps: int = 300, rounds: int = 7, repeats: int = 50, seeds: tuple[int, ...] = ()) -> dict:
    """Everything the report prints, as numbers (see the module's docstring); ``measure_steps`` 0: the floor
    alone (throughput.py measures the rate in its own process)."""
    cfg = speed_config(env, algo, aux, threads=threads, **({"precision": precision} if precision else {}))
    torch.set_num_threads(cfg.threads)
    trial = Trial(cfg)
    trial.run(progress=False, until=WARMUP + 50)  # fill the buffer; the first updates outside the clock
    recorder = Recorder()
    with recorder:
        for _ in range(record_steps):
            train_step(trial, recorder)
    measured = [0.0, 0.0, 0.0]
    for _ in range(measure_steps):
        for i, seconds in enumerate(train_step(trial)):
            measured[i] += seconds
    precision = trial.precision
    trial.close()
    rows = []
    for mm, count in sorted(recorder.counts.items(), key=lambda kv: (PHASES.index(kv[0].phase), -kv[0].flops)):
        seconds = time_alone(mm, rounds, repeats)
        batched = {k: time_alone(mm, rounds, max(repeats // k, 5), leading=k) / seconds for k in seeds}
        rows.append({"phase": mm.phase, "op": mm.op, "mkn": mm.mkn, "layout": mm.layout,
                     "dtype": str(mm.operands[-1].dtype).removeprefix("torch."), "per_step": count / record_steps,
                     "us": 1e6 * seconds, "gflops": mm.flops / seconds / 1e9, "flops": mm.flops, "batched": batched})
    floor = {p: sum(r["per_step"] * r["us"] for r in rows if r["phase"] == p) / 1000 for p in PHASES}
    total_floor = sum(floor.values())
    in_sequence = 1000 * time_in_sequence(recorder.order, record_steps, rounds)
    out = {"env": env, "algo": algo, "aux": aux, "precision": precision, "threads": threads, "machine": machine(),
           "sequence_ms": in_sequence, "rows": rows,
           "gflop_per_step": sum(r["per_step"] * r["flops"] for r in rows) / 1e9,
           "floor_ms": total_floor, "ceiling_steps_per_sec": 1000 / total_floor, "phase_floor_ms": floor}
    if measure_steps:
        step_ms = {p: 1000 * s / measure_steps for p, s in zip(PHASES, measured, strict=True)}
        total_ms = sum(step_ms.values())
        out |= {"phase_ms": step_ms, "measured_steps_per_sec": 1000 / total_ms, "of_ceiling": total_floor / total_ms}
    if seeds:  # one step of K seeds at once, over K steps one at a time
        out["batched_seeds"] = {
            k: sum(r["per_step"] * r["us"] * r["batched"][k] for r in rows) / (k * total_floor * 1000) for k in seeds}
    return out


def report(result: dict) -> str:
    lines = [result["machine"],
             f"{result['env']} {result['algo']} {result['aux']}, precision {result['precision']}, "
             f"{result['threads']} thread(s): every matmul of one training step (act + updates, forward and "
             "backward), timed alone"]
    seeds = sorted(result.get("batched_seeds", {}))
    head = f"  {'phase':<14} {'op':<7} {'batch x m x k x n':>20} {'layout':>6} {'dtype':>8} {'per step':>8} " \
           f"{'us each':>9} {'GFLOP/s':>8}" + "".join(f" {'K=' + str(k) + ' /1':>7}" for k in seeds)
    lines.append(head)
    for r in result["rows"]:
        shape = " x ".join(str(v) for v in r["mkn"])
        lines.append(f"  {r['phase']:<14} {r['op']:<7} {shape:>20} {r['layout']:>6} {r['dtype']:>8} "
                     f"{r['per_step']:>8.2f} {r['us']:>9.1f} {r['gflops']:>8.1f}"
                     + "".join(f" {r['batched'][k]:>7.2f}" for k in seeds))
    lines.append(f"  {result['gflop_per_step']:.3f} GFLOP per step; matmul floor {result['floor_ms']:.2f} ms: "
                 f"ceiling {result['ceiling_steps_per_sec']:.1f} steps/s")
    lines.append(f"  the same matmuls replayed in their order, each on operands of its own: "
                 f"{result['sequence_ms']:.2f} ms per step (above the floor: what a step's working set costs them)")
    if "phase_ms" in result:
        lines.append(f"  measured: {result['measured_steps_per_sec']:.1f} steps/s = {100 * result['of_ceiling']:.0f}% "
                     "of the ceiling; per phase, ms (matmul floor / measured / the rest):")
        for p in PHASES:
            floor, ms = result["phase_floor_ms"][p], result["phase_ms"][p]
            lines.append(f"    {p:<14} {floor:7.2f} {ms:7.2f} {ms - floor:7.2f}")
    if seeds:
        lines.append("  one step's matmuls for K seeds batched (bmm), over K steps alone: "
                     + ", ".join(f"K={k}: {v:.2f}" for k, v in result["batched_seeds"].items())
                     + " (1.00: no gain from batching seeds, compute-bound; well under 1: dispatch-bound)")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default=ENV)
    parser.add_argument("--algo", default="td3")
    parser.add_argument("--aux", default="fsp")
    parser.add_argument("--precision", help="the trial's precision (default: its config's, auto)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--record-steps", type=int, default=4, help="training steps recorded (counts per step: mean)")
    parser.add_argument("--measure-steps", type=int, default=300, help="training steps timed for the measured rate")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--seeds", type=int, nargs="*", default=[], help="also time K seeds batched (e.g. 2 4 8)")
    parser.add_argument("--json", action="store_true", help="print one JSON line instead of the table")
    args = parser.parse_args()
    result = ceiling(args.env, args.algo, args.aux, precision=args.precision, threads=args.threads,
                     record_steps=args.record_steps, measure_steps=args.measure_steps, rounds=args.rounds,
                     repeats=args.repeats, seeds=tuple(args.seeds))
    print(json.dumps(result, default=str) if args.json else report(result), flush=True)


if __name__ == "__main__":
    main()
