"""`estimator.ObjectInHandTracker`: the estimated object carried with the hand that closed on it and lifted it."""

from __future__ import annotations

import pytest
import torch

from lerobot_saivla.estimator import ObjectInHandTracker

OPEN, SHUT = 0.08, 0.04  # hand openings, m
OBJECT = torch.tensor([0.10, 0.00, 0.02])  # where the object rests


def hands(task_hand: list[float], task_opening: float, other_opening: float = OPEN):
    """(1, 2, 3) grasp centres (the task hand, the other hand far away) and (1, 2) openings."""
    centres = torch.tensor([[task_hand, [-0.3, 0.0, 0.2]]])
    return centres, torch.tensor([[task_opening, other_opening]])


def test_a_hand_that_closes_on_the_object_and_lifts_it_carries_it_until_it_opens():
    tracker = ObjectInHandTracker()
    resting_reading = OBJECT + torch.tensor([0.004, -0.003, 0.001])  # the view on the table: a few mm off
    assert tracker.update(*hands([0.1, 0.0, 0.15], OPEN)) is None  # no reading yet
    told = tracker.update(*hands([0.1, 0.0, 0.15], OPEN), resting_reading[None])
    torch.testing.assert_close(told[0], resting_reading)  # no hold: the reading passes through
    tracker.update(*hands([0.1, 0.0, 0.03], OPEN))  # down to the object, between readings
    tracker.update(*hands([0.101, 0.001, 0.021], SHUT))  # closes here: the offset is kept from this step
    offset = resting_reading - torch.tensor([0.101, 0.001, 0.021])
    tracker.update(*hands([0.101, 0.001, 0.035], SHUT))  # 1.4 cm up: not yet lifted
    assert tracker.holder.item() == -1
    carried_reading = torch.tensor([0.13, 0.02, 0.08])  # the view of the hidden object, 2-3 cm off
    told = tracker.update(*hands([0.12, 0.0, 0.07], SHUT), carried_reading[None])
    assert tracker.holder.item() == 0
    torch.testing.assert_close(told[0], torch.tensor([0.12, 0.0, 0.07]) + offset)
    told = tracker.update(*hands([0.2, 0.05, 0.07], SHUT))  # carried further, no reading: follows the hand
    torch.testing.assert_close(told[0], torch.tensor([0.2, 0.05, 0.07]) + offset)
    tracker.update(*hands([0.2, 0.05, 0.03], OPEN))  # set down and opened: let go
    set_down = torch.tensor([0.203, 0.052, 0.02])
    told = tracker.update(*hands([0.2, 0.05, 0.1], OPEN), set_down[None])
    assert tracker.holder.item() == -1
    torch.testing.assert_close(told[0], set_down)


def test_a_hand_that_closes_beside_the_object_or_drops_it_carries_nothing():
    beside = ObjectInHandTracker()
    beside.update(*hands([0.1, 0.0, 0.15], OPEN), OBJECT[None])
    beside.update(*hands([0.16, 0.0, 0.02], SHUT))  # 6 cm beside: a miss
    reading = OBJECT[None] + 0.001
    told = beside.update(*hands([0.16, 0.0, 0.1], SHUT), reading)
    assert beside.holder.item() == -1
    torch.testing.assert_close(told, reading)

    dropped = ObjectInHandTracker()
    dropped.update(*hands([0.1, 0.0, 0.15], OPEN), OBJECT[None])
    dropped.update(*hands([0.1, 0.0, 0.02], SHUT))
    dropped.update(*hands([0.1, 0.0, 0.15], SHUT))
    assert dropped.holder.item() == 0
    carried_far_off = torch.tensor([[0.13, 0.03, 0.12]])  # 5 cm off: a poor view of the hidden object, still held
    torch.testing.assert_close(
        dropped.update(*hands([0.1, 0.0, 0.15], SHUT), carried_far_off), torch.tensor([[0.1, 0.0, 0.15]])
    )
    on_the_table = torch.tensor([[0.1, 0.0, 0.02]])  # the view sees it back on the table, 13 cm below the hand
    torch.testing.assert_close(dropped.update(*hands([0.1, 0.0, 0.15], SHUT), on_the_table), on_the_table)
    assert dropped.holder.item() == -1


def test_the_other_hand_closed_from_the_start_takes_nothing_and_episodes_are_independent():
    tracker = ObjectInHandTracker()
    tracker.update(*hands([0.1, 0.0, 0.15], OPEN, other_opening=SHUT), OBJECT[None])
    tracker.update(*hands([0.1, 0.0, 0.15], OPEN, other_opening=SHUT - 0.01))  # narrows further, far away
    tracker.update(*hands([0.1, 0.0, 0.15], OPEN, other_opening=SHUT - 0.01))
    assert tracker.holder.item() == -1
    tracker.reset()
    assert tracker.update(*hands([0.1, 0.0, 0.15], OPEN)) is None


def test_bad_shapes_and_a_new_batch_without_reset_are_refused():
    tracker = ObjectInHandTracker()
    with pytest.raises(ValueError, match=r"grasp_centres \(B, A, 3\), openings \(B, A\), an estimate \(B, 3\) or None"):
        tracker.update(torch.zeros(1, 2, 3), torch.zeros(1, 2), torch.zeros(1, 10))
    tracker.update(torch.zeros(1, 2, 3), torch.zeros(1, 2), torch.zeros(1, 3))
    with pytest.raises(ValueError, match=r"follows \(1, 2\) \(episodes, hands\); this step has \(2, 2\). Call reset"):
        tracker.update(torch.zeros(2, 2, 3), torch.zeros(2, 2))


def test_the_offset_loses_its_component_along_the_axis_the_hand_closed_on():
    """The fingers centre the object between them: a hand that closes 1.5 cm off the object along its closing axis
    (and 0.5 cm off across it) carries it 0.5 cm off, across the axis only."""
    tracker = ObjectInHandTracker()
    axes = torch.tensor([[[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]])  # (1, A, 3): the task hand closes along y
    tracker.update(*hands([0.1, 0.0, 0.15], OPEN), OBJECT[None], closing_axes=axes)
    tracker.update(*hands([0.105, -0.015, 0.02], SHUT), closing_axes=axes)
    told = tracker.update(*hands([0.105, -0.015, 0.1], SHUT), closing_axes=axes)
    torch.testing.assert_close(told[0], torch.tensor([0.1, -0.015, 0.1]))  # offset (-0.5 cm, 0, 0)
    with pytest.raises(ValueError, match=r"closing_axes \(B, A, 3\) or None; got .*\(1, 3\)"):
        tracker.update(*hands([0.1, 0.0, 0.1], SHUT), closing_axes=torch.zeros(1, 3))


def test_the_closing_axis_is_the_grasp_frames_y_axis_and_turns_with_the_wrist():
    import math

    import numpy as np

    from lerobot_saivla.robot.kinematics import closing_axes, end_effector_state, home_rotations, rotation_matrix
    from lerobot_saivla.robot.model import ARMS, EE_ROTATION_SLICES, HOME_STATE

    home = end_effector_state(HOME_STATE)  # (14,): zero rotation vectors
    axes = closing_axes(home)
    for index, arm in enumerate(ARMS):
        np.testing.assert_allclose(axes[index], home_rotations()[arm][:, 1], atol=1e-9)
    turned = home.copy()
    turned[EE_ROTATION_SLICES["right"]] = [0.0, 0.0, math.radians(30)]  # the wrist yawed 30° about the world z
    np.testing.assert_allclose(closing_axes(turned)[ARMS.index("right")],
                               rotation_matrix(np.array([0.0, 0.0, math.radians(30)])) @ axes[ARMS.index("right")],
                               atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(closing_axes(np.stack([home, turned])), np.stack([axes, closing_axes(turned)]))


def test_an_object_let_go_rests_where_the_hand_set_it_down_for_the_next_grasp():
    """A set-down leaves the object where the hand let it go, so a re-grasp there, the hand still hiding it (no
    unhidden reading since), takes it at the offset it closed at, not from where it lay before the carry."""
    tracker = ObjectInHandTracker()
    tracker.update(*hands([0.1, 0.0, 0.3], OPEN), OBJECT[None])
    tracker.update(*hands([0.1, 0.0, 0.021], SHUT))
    tracker.update(*hands([0.1, 0.0, 0.1], SHUT))  # lifted: held
    tracker.update(*hands([0.2, 0.05, 0.021], SHUT))  # carried 11 cm and set down
    let_go = tracker.update(*hands([0.2, 0.05, 0.021], OPEN))
    set_down = torch.tensor([0.2, 0.05, 0.021]) + (OBJECT - torch.tensor([0.1, 0.0, 0.021]))
    assert tracker.holder.item() == -1
    torch.testing.assert_close(tracker.resting[0], set_down)
    torch.testing.assert_close(let_go[0], set_down)  # no reading since: where it was let go, not the last reading
    hidden = set_down + torch.tensor([0.02, 0.0, 0.0])  # read with the hand over it: 2 cm off, not a resting reading
    tracker.update(*hands([0.2, 0.05, 0.03], OPEN), hidden[None])
    tracker.update(*hands([0.2, 0.05, 0.021], SHUT))  # re-grasps it where it lies and lifts
    carried = tracker.update(*hands([0.2, 0.05, 0.1], SHUT))
    assert tracker.holder.item() == 0
    regrasp = torch.tensor([0.2, 0.05, 0.021])
    torch.testing.assert_close(carried[0], torch.tensor([0.2, 0.05, 0.1]) + (set_down - regrasp))
