"""The retriever's semi-MDP bookkeeping against hand-computed intervals."""

import torch

from racon_warp.learning.decisions import DecisionAccumulator


def run_interval(rewards, dones, time_outs, values, gamma=0.5):
    acc = DecisionAccumulator(len(rewards[0]), gamma, "cpu")
    acc.begin()
    for k in range(len(rewards)):
        acc.add(
            k, torch.tensor(rewards[k]), torch.tensor(dones[k]), torch.tensor(time_outs[k]), torch.tensor(values[k])
        )
    return acc


def test_interval_reward_discount_end_and_time_out_bootstrap():
    # four environments, an interval of four steps, gamma 0.5, per-step rewards 1, 2, 3, 4:
    #   env 0 runs through:                      1 + 0.5*2 + 0.25*3 + 0.125*4          = 3.25
    #   env 1 falls after step 1 (terminal):     1 + 0.5*2                             = 2.0
    #   env 2 times out after step 2, V = 10:    1 + 0.5*2 + 0.25*3 + 0.5**3 * 10      = 4.0
    #   env 3 falls after step 0, then resets; what its new episode earns is not this decision's: 1.0
    r = [[1.0] * 4, [2.0] * 4, [3.0] * 4, [4.0] * 4]
    d = [
        [False, False, False, True],
        [False, True, False, False],
        [False, False, True, False],
        [False, False, False, False],
    ]
    to = [[0.0] * 4, [0.0] * 4, [0.0, 0.0, 1.0, 0.0], [0.0] * 4]
    v = [[7.0] * 4, [7.0] * 4, [7.0, 7.0, 10.0, 7.0], [7.0] * 4]
    acc = run_interval(r, d, to, v)
    torch.testing.assert_close(acc.reward, torch.tensor([3.25, 2.0, 4.0, 1.0]))
    assert acc.ended.tolist() == [False, True, True, True]


def test_second_end_in_one_interval_changes_nothing():
    # env 0 falls after step 0 and its new episode times out after step 2: neither the later
    # reward nor the later time-out's bootstrap belongs to this decision
    acc = run_interval([[1.0], [5.0], [5.0]], [[True], [False], [True]], [[0.0], [0.0], [1.0]], [[9.0], [9.0], [9.0]])
    torch.testing.assert_close(acc.reward, torch.tensor([1.0]))
    assert acc.ended.tolist() == [True]


def test_begin_clears_the_interval():
    acc = run_interval([[1.0]], [[True]], [[1.0]], [[2.0]])
    acc.begin()
    acc.add(0, torch.tensor([3.0]), torch.tensor([False]), torch.tensor([0.0]), torch.tensor([2.0]))
    torch.testing.assert_close(acc.reward, torch.tensor([3.0]))
    assert acc.ended.tolist() == [False]
