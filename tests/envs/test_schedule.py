"""Tests of ContinualSchedule: one pass over (mode, frames) stages, driven by frame counts."""

import pytest

from torchrl_options.envs import ContinualSchedule


def test_boundaries_and_stage_at_follow_the_frame_counts():
    schedule = ContinualSchedule([("a", 3), ("b", 2), ("c", 4)])
    assert schedule.boundaries == [3, 5, 9]
    assert schedule.total_frames == 9
    assert [schedule.stage_at(f) for f in range(11)] == [0, 0, 0, 1, 1, 2, 2, 2, 2, 2, 2]


def test_advance_reports_a_change_exactly_at_each_boundary_in_order_once():
    schedule = ContinualSchedule([("a", 3), ("b", 2), ("c", 4)])
    changes, modes = [], []
    for _ in range(12):
        modes.append(schedule.current_mode)
        changes.append(schedule.advance(1))
    assert [i + 1 for i, c in enumerate(changes) if c] == [3, 5]
    assert modes == ["a"] * 3 + ["b"] * 2 + ["c"] * 7
    assert schedule.finished and schedule.current_mode == "c"


def test_advance_by_many_frames_can_skip_a_stage():
    schedule = ContinualSchedule([("a", 3), ("b", 2), ("c", 4)])
    assert schedule.advance(6)
    assert schedule.stage_index == 2


@pytest.mark.parametrize("frames", [0, -5, 2.5, True])
def test_non_positive_or_non_int_frames_raise(frames):
    with pytest.raises(ValueError, match="frames must be a positive int"):
        ContinualSchedule([("a", 10), ("b", frames)])


def test_empty_schedule_and_revisits_raise():
    with pytest.raises(ValueError, match="non-empty"):
        ContinualSchedule([])
    with pytest.raises(ValueError, match="visits each mode once"):
        ContinualSchedule([("a", 1), ("b", 1), ("a", 1)])
    assert ContinualSchedule([("a", 1), ("a", 1)], allow_revisits=True).boundaries == [1, 2]


def test_resolve_maps_names_to_indices_and_rejects_unknown_names():
    schedule = ContinualSchedule([("b", 2), (0, 3)])
    assert schedule.resolve(["a", "b"]).stages == [(1, 2), (0, 3)]
    with pytest.raises(ValueError, match="not one of the env's modes"):
        ContinualSchedule([("z", 2)]).resolve(["a", "b"])
    with pytest.raises(ValueError, match="out of range"):
        ContinualSchedule([(5, 2)]).resolve(["a", "b"])


def test_split_divides_frames_per_worker_and_requires_divisibility():
    schedule = ContinualSchedule([("a", 40), ("b", 20)])
    assert schedule.split(4).stages == [("a", 10), ("b", 5)]
    with pytest.raises(ValueError, match="divisible by num_workers=3"):
        schedule.split(3)


def test_state_dict_round_trip_and_mismatch_raises():
    schedule = ContinualSchedule([("a", 3), ("b", 2)])
    schedule.advance(4)
    other = ContinualSchedule([("a", 3), ("b", 2)])
    other.load_state_dict(schedule.state_dict())
    assert other.frames_done == 4 and other.current_mode == "b"
    with pytest.raises(ValueError, match="does not match"):
        ContinualSchedule([("a", 3), ("c", 2)]).load_state_dict(schedule.state_dict())


def test_warns_only_for_frames_past_the_schedule(caplog):
    """Exactly the scheduled frames (every run of the recipe) is silent; one more frame warns once."""
    schedule = ContinualSchedule([("a", 3), ("b", 2)])
    with caplog.at_level("WARNING", logger="torchrl_options.envs.schedule"):
        schedule.advance(5)
        assert schedule.finished and not caplog.records
        schedule.advance(1)
        schedule.advance(1)
    assert [r.getMessage() for r in caplog.records] == [
        "ContinualSchedule finished after 5 frames; staying on mode 'b'."
    ]
