import pytest
import torch

from workers.auxiliary import AuxTaskError, aux_target, check_task, target_size
from workers.replay import Batch


def hand_made_batch() -> Batch:
    obs = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    next_obs = torch.tensor([[1.5, 1.0, 9.0], [4.0, 7.0, 0.0]])
    return Batch(obs=obs, act=torch.tensor([[0.1], [-0.2]]), rew=torch.tensor([-3.0, 0.5]), next_obs=next_obs,
                 terminated=torch.zeros(2), truncated=torch.zeros(2))


def test_reward_prediction_target_is_the_next_reward():
    assert aux_target("rwp", hand_made_batch(), 3).tolist() == [[-3.0], [0.5]]
    assert target_size("rwp", 3) == 1


def test_forward_state_prediction_target_is_the_next_observation_slice():
    assert aux_target("fsp", hand_made_batch(), 2).tolist() == [[1.5, 1.0], [4.0, 7.0]]
    assert target_size("fsp", 2) == 2


def test_forward_state_difference_target_is_next_minus_current():
    assert aux_target("fsdp", hand_made_batch(), 3).tolist() == [[0.5, -1.0, 6.0], [0.0, 2.0, -6.0]]


@pytest.mark.parametrize(("task", "reason"), [("sr", "already"), ("inv", "gradient")])
def test_sr_and_inv_are_refused_with_the_papers_reason(task, reason):
    with pytest.raises(AuxTaskError, match=reason):
        check_task(task)


def test_unknown_task_lists_the_valid_ones():
    with pytest.raises(AuxTaskError, match="none, rwp, fsp, fsdp"):
        check_task("fsq")
