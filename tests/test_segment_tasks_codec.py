"""codec.segments.SegmentPlan / assemble: segments encoded one by one, each by a plan of its
own (as separate processes do, segment 0's bpvf hint carried through JSON), assembled into
the stream `encode` gives, byte for byte."""

from __future__ import annotations

import io
import json
from typing import Any

import pytest

from codec.segments import SegmentPlan, assemble, encode, hint_from_dict, hint_to_dict
from tests.service_helpers import grid_animation


@pytest.mark.parametrize("target", [{"kg": 0.5}])  # bpvf: tests/test_segment_tasks.py
def test_segments_apart_assemble_to_the_stream(target: dict[str, Any]) -> None:
    anim = grid_animation(6, 8, 52)
    ref = encode(anim, segment_frames=16, levels=3, **target)
    first = SegmentPlan(anim, segment_frames=16, levels=3, **target)
    assert first.count == 3 and first.frames(0) == (0, 17) and first.frames(2) == (32, 52)
    body0, hint = first.encode(0)
    carried = json.loads(json.dumps(hint_to_dict(hint)))
    assert (carried is None) == ("kg" in target)
    bodies = [body0]
    for i in reversed(range(1, first.count)):  # a fresh plan per segment, last first
        plan = SegmentPlan(anim, segment_frames=16, levels=3, **target)
        bodies.insert(1, plan.encode(i, hint_from_dict(carried))[0])
    out = io.BytesIO()
    assert assemble(first.head, bodies, out) == len(ref)
    assert out.getvalue() == ref


def test_assemble_refuses_segments_out_of_order() -> None:
    anim = grid_animation(6, 8, 40)
    plan = SegmentPlan(anim, segment_frames=16, levels=3, kg=0.5)
    bodies = [plan.encode(i)[0] for i in range(plan.count)]
    with pytest.raises(ValueError, match="segment 1: its SEGMENT chunk names segment 0"):
        assemble(plan.head, [bodies[0], bodies[0]], io.BytesIO())
    with pytest.raises(ValueError, match="segment 0: its chunks do not start"):
        assemble(plan.head, [bodies[0][5:]], io.BytesIO())
    with pytest.raises(ValueError, match="out of range"):
        plan.encode(plan.count)
