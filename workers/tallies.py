"""A trial's training metrics summed between reports, read on the host once per report.

An update returns its metrics as 0-d tensors (``Metrics``; a float is accepted too): on a GPU reading
one (``.item()``) waits for the device, so a tally there keeps the sums on the device and reads them
all at once, with one synchronisation, when the trial reports (every ``log_every`` steps); a
non-finite loss is then caught at that report, its step named as the report's. On a CPU reading a
value costs nothing, so each is read and checked at the step it was made (workers.guards).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from workers.guards import check_metrics

Metrics = Mapping[str, "torch.Tensor | float"]
"""One update's metrics, namespaced (``train/critic_loss``): 0-d tensors (detached) or floats."""


class Tally:
    """Sums and counts of each metric since the last ``drain``."""

    def __init__(self, *, eager: bool):
        self.eager = eager
        """Read and check each value when added (a CPU trial), not only when drained (a GPU one)."""
        self.sums: dict[str, torch.Tensor | float] = {}
        self.counts: dict[str, int] = {}

    def add(self, step: int, metrics: Metrics) -> None:
        if self.eager:
            metrics = {k: float(v) for k, v in metrics.items()}
            check_metrics(step, metrics)
        for k, v in metrics.items():
            self.sums[k] = self.sums.get(k, 0.0) + (v.detach() if isinstance(v, torch.Tensor) else v)
            self.counts[k] = self.counts.get(k, 0) + 1

    def drain(self, step: int) -> dict[str, float]:
        """The mean of each metric since the last drain (one host read of the device's sums), checked finite."""
        sums = self.values()
        out = {k: sums[k] / self.counts[k] for k in sums}
        self.sums, self.counts = {}, {}
        check_metrics(step, out)
        return out

    def values(self) -> dict[str, float]:
        """The sums as floats (one host read for those kept on a device)."""
        tensors = [k for k, v in self.sums.items() if isinstance(v, torch.Tensor)]
        read = dict(zip(tensors, torch.stack([self.sums[k] for k in tensors]).tolist(), strict=True)) if tensors else {}
        return {k: read[k] if k in read else float(v) for k, v in self.sums.items()}

    def state(self) -> tuple[dict[str, float], dict[str, int]]:
        return self.values(), dict(self.counts)

    def load(self, state: tuple[Mapping[str, float], Mapping[str, int]]) -> None:
        sums, counts = state
        self.sums, self.counts = dict(sums), dict(counts)
