"""The one place where GTSAM keys are composed.

A key is a 64-bit integer laid out like a `gtsam.Symbol`, so GTSAM's printers still show it as
`x<n>`: 8 bits of tag ('x'), then 24 bits of agent index, then 32 bits of keyframe index. That
holds 16.7 million agents and 4 billion keyframes each; `gtsam.symbol(chr(ord('a') + i), t)`
would run out of characters past 31 agents.
"""

from __future__ import annotations

POSE_TAG = ord("x")
AGENT_BITS = 24
KEYFRAME_BITS = 32
MAX_AGENTS = 1 << AGENT_BITS
MAX_KEYFRAMES = 1 << KEYFRAME_BITS
_TAG_SHIFT = AGENT_BITS + KEYFRAME_BITS


def pose_key(agent_index: int, keyframe_index: int) -> int:
    """Key of the Pose2 of agent `agent_index` at its keyframe `keyframe_index`."""
    if not 0 <= agent_index < MAX_AGENTS:
        raise ValueError(f"agent index {agent_index} outside [0, {MAX_AGENTS})")
    if not 0 <= keyframe_index < MAX_KEYFRAMES:
        raise ValueError(f"keyframe index {keyframe_index} outside [0, {MAX_KEYFRAMES})")
    return (POSE_TAG << _TAG_SHIFT) | (agent_index << KEYFRAME_BITS) | keyframe_index


def split_pose_key(key: int) -> tuple[int, int]:
    """(agent_index, keyframe_index) of a key made by `pose_key`."""
    if key >> _TAG_SHIFT != POSE_TAG:
        raise ValueError(f"key {key} is not a pose key")
    return (key >> KEYFRAME_BITS) & (MAX_AGENTS - 1), key & (MAX_KEYFRAMES - 1)


def key_label(key: int) -> str:
    """Readable form for logs and rejection records: `x<agent>.<keyframe>`."""
    agent_index, keyframe_index = split_pose_key(key)
    return f"x{agent_index}.{keyframe_index}"
