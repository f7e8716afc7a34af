"""A survivor of `make mutation` in world (seeded sample of 80, seed 1): the box's half-open upper
edge on the y axis (SPEC 10: a point is inside while lo <= v < hi, hi = max + 0.5)."""

from __future__ import annotations

from shared.world.geometry import WorldSpec


def test_the_box_is_half_open_at_its_upper_edge_on_both_axes() -> None:
    box = WorldSpec(-50, 50, "box")
    assert box.contains(50.4999, 50.4999)
    assert not box.contains(0.0, 50.5) and not box.contains(50.5, 0.0)
    assert box.contains(-50.5, -50.5)
