"""Arm layouts: where a dataset's dims go in the 16-slot hybrid action space, read from its meta.json."""

from __future__ import annotations

import numpy as np
import pytest

from dexvla.data.errors import DexdataError
from dexvla.data.layout import arm_sizes, dataset_slots, describe_slots, hybrid_slots
from dexvla.data.transforms import PadDims

EE = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
ALOHA = [f"{arm}/{n}" for arm in ("left", "right") for n in EE]
PANDA_JOINTS = [f"joint{i}" for i in range(1, 8)] + ["gripper"]


def test_single_arm_data_fills_the_first_half():
    assert dataset_slots(7, 16, EE, [6]) == list(range(7))  # 6 pose dims + gripper
    assert dataset_slots(8, 16, PANDA_JOINTS, [7]) == list(range(8))  # a 7-DoF arm + gripper: the whole half


def test_dual_arm_data_fills_both_halves():
    """ALOHA's 14 dims go to 0-6 and 8-14, not to today's first 14 slots: its right arm starts where a right arm
    starts in every dataset."""
    assert arm_sizes(14, ALOHA, [6, 13]) == [7, 7]
    assert dataset_slots(14, 16, ALOHA, [6, 13]) == [*range(7), *range(8, 15)]
    assert describe_slots(dataset_slots(14, 16, ALOHA)) == "0-6, 8-14"


def test_arms_are_read_from_what_meta_json_tells():
    unprefixed = EE + EE  # no "<arm>/" prefixes: each arm ends with its gripper
    assert arm_sizes(14, unprefixed) == [7, 7]
    assert arm_sizes(14, [], [6, 13]) == [7, 7]  # no names: the gripper dims close each arm
    assert arm_sizes(14) == [7, 7] and arm_sizes(16) == [8, 8]  # nothing: the dim count
    assert arm_sizes(7) == [7] and arm_sizes(10) == [10]
    assert arm_sizes(9, [f"j{i}" for i in range(9)], [3, 8]) == [4, 5]
    assert arm_sizes(9, [f"j{i}" for i in range(9)], [4]) == [9]  # dims after the last gripper join the last arm
    assert arm_sizes(0) == []


def test_layouts_that_do_not_fit_one_arm_per_half_take_the_first_slots():
    assert hybrid_slots([9, 5], 16) == list(range(14))  # an arm wider than its half
    assert hybrid_slots([4, 4, 4], 16) == list(range(12))  # three arms
    assert hybrid_slots([7, 7], 14) == list(range(14))  # a 14-wide model: 7 + 7 fill it
    with pytest.raises(DexdataError, match="17 dims do not fit the model's 16"):
        hybrid_slots([9, 8], 16)


def test_pad_dims_places_state_and_actions_by_their_own_slots():
    pad = PadDims(16, index=[*range(7), *range(8, 15)], state_index=list(range(5)))
    out = pad({"state": np.arange(5, dtype=np.float32) + 1, "actions": np.ones((2, 14), np.float32)})
    assert out["state_dim_mask"].tolist() == [True] * 5 + [False] * 11
    assert np.flatnonzero(out["action_dim_mask"]).tolist() == [*range(7), *range(8, 15)]
    assert out["actions"][:, [7, 15]].sum() == 0 and out["state"][:5].tolist() == [1, 2, 3, 4, 5]
    np.testing.assert_array_equal(pad.inverse(out)["actions"], np.ones((2, 14)))
    with pytest.raises(DexdataError, match="state_index places 5 dims, the data has 6"):
        pad({"state": np.zeros(6, np.float32)})
