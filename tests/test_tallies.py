"""workers.tallies: training metrics summed between reports, read once per report (no host sync per step on
a GPU), a non-finite one caught where it is read."""

from __future__ import annotations

import math

import pytest
import torch

from workers.guards import Diverged
from workers.tallies import Tally


@pytest.mark.parametrize("eager", [True, False])
def test_a_tally_reports_the_mean_of_each_metric_since_the_last_drain(eager):
    tally = Tally(eager=eager)
    for value in (1.0, 2.0, 6.0):
        tally.add(10, {"train/critic_loss": torch.tensor(value), "train/episode_return": value})
    tally.add(11, {"train/actor_loss": torch.tensor(-3.0)})
    assert tally.drain(20) == {"train/critic_loss": 3.0, "train/episode_return": 3.0, "train/actor_loss": -3.0}
    assert tally.drain(30) == {}


def test_a_cpu_tally_catches_a_non_finite_value_at_its_step_a_device_one_at_the_report():
    eager = Tally(eager=True)
    with pytest.raises(Diverged) as caught:
        eager.add(7, {"train/critic_loss": torch.tensor(math.nan)})
    assert caught.value.step == 7 and caught.value.what == "train/critic_loss"
    deferred = Tally(eager=False)
    deferred.add(7, {"train/critic_loss": torch.tensor(math.inf)})  # kept as a tensor: nothing read yet
    assert isinstance(deferred.sums["train/critic_loss"], torch.Tensor)
    deferred.add(8, {"train/critic_loss": torch.tensor(1.0)})
    with pytest.raises(Diverged) as caught:
        deferred.drain(500)
    assert caught.value.step == 500 and caught.value.what == "train/critic_loss"


def test_a_tally_survives_a_checkpoint_as_floats():
    tally = Tally(eager=False)
    tally.add(1, {"aux/loss": torch.tensor(2.0)})
    tally.add(2, {"aux/loss": torch.tensor(4.0)})
    state = tally.state()
    assert state == ({"aux/loss": 6.0}, {"aux/loss": 2})
    again = Tally(eager=False)
    again.load(state)
    again.add(3, {"aux/loss": torch.tensor(0.0)})
    assert again.drain(3) == {"aux/loss": 2.0}
