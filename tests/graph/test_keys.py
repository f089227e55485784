import pytest

from graph.keys import MAX_AGENTS, key_label, pose_key, split_pose_key


@pytest.mark.parametrize("agent_index", [0, 1, 31, 32, 999, 1000, 4999, 5000])
@pytest.mark.parametrize("keyframe_index", [0, 1, 123_456, 2**32 - 1])
def test_pose_key_round_trips(agent_index: int, keyframe_index: int) -> None:
    assert split_pose_key(pose_key(agent_index, keyframe_index)) == (agent_index, keyframe_index)


def test_pose_keys_are_distinct_for_5000_agents() -> None:
    keys = {pose_key(agent, keyframe) for agent in range(5001) for keyframe in range(3)}
    assert len(keys) == 5001 * 3
    assert key_label(pose_key(4321, 7)) == "x4321.7"


@pytest.mark.parametrize("agent_index, keyframe_index", [(-1, 0), (MAX_AGENTS, 0), (0, 2**32)])
def test_pose_key_refuses_out_of_range(agent_index: int, keyframe_index: int) -> None:
    with pytest.raises(ValueError):
        pose_key(agent_index, keyframe_index)
