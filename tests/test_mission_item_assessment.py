"""Unit tests of the item assessment function."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bus_schema import world
from bus_schema.messages import Colour, Item, ItemAssessmentRequest
from services.item_assessment.assess import Camera, assess, item_bearing, item_distance

F = world.FOCAL_LENGTH


def item(x: int = 0, diameter: int = 40, colour: Colour = Colour.RED, value: int | None = None) -> Item:
    values = {Colour.RED: 5, Colour.GREEN: 10, Colour.BLUE: 15}
    return Item(x=x, y=0, diameter=diameter, colour=colour, value=values[colour] if value is None else value)


class TestGeometry:
    def test_distance_follows_similar_triangles(self) -> None:
        """Distance is f * diameter / pixel diameter."""
        assert item_distance(item(diameter=40), Camera()) == pytest.approx(F * 0.15 / 40)

    def test_focal_length_matches_the_camera(self) -> None:
        """The default focal length is 320 / tan(FOV / 2), about 530.5 px."""
        assert F == pytest.approx(320 / math.tan(1.085595 / 2))
        assert F == pytest.approx(530.5, abs=0.1)

    def test_bearing_is_left_positive(self) -> None:
        """An item left of the image centre has a positive bearing."""
        assert item_bearing(item(x=100), Camera()) == pytest.approx(math.atan2(100, F))
        assert item_bearing(item(x=-100), Camera()) < 0

    def test_zero_diameter_has_no_distance(self) -> None:
        """A zero pixel diameter cannot be ranged."""
        assert item_distance(item(diameter=0), Camera()) is None

    def test_camera_refuses_nonsense(self) -> None:
        """A non-positive focal length or diameter is refused."""
        with pytest.raises(ValueError, match="focal length"):
            Camera(focal_length=0.0)
        with pytest.raises(ValueError, match="diameter"):
            Camera(item_diameter=-1.0)


class TestAssess:
    def test_empty_list_finds_nothing(self) -> None:
        """No items means found=false."""
        reply = assess(ItemAssessmentRequest(items=[]))
        assert not reply.found
        assert reply.item is None

    def test_picks_the_nearest(self) -> None:
        """The item with the largest pixel diameter (nearest) wins, whatever its value."""
        far_blue, near_red = item(diameter=20, colour=Colour.BLUE), item(x=50, diameter=60, colour=Colour.RED)
        reply = assess(ItemAssessmentRequest(items=[far_blue, near_red]))
        assert reply.found
        assert reply.item == near_red
        assert reply.value == 5
        assert reply.distance == pytest.approx(F * 0.15 / 60)
        assert reply.bearing == pytest.approx(math.atan2(50, F))

    def test_threshold_excludes_cheap_items(self) -> None:
        """Items not worth more than value_threshold are ignored."""
        items = [item(diameter=60), item(diameter=20, colour=Colour.GREEN)]
        reply = assess(ItemAssessmentRequest(items=items, value_threshold=5))
        assert reply.item is not None
        assert reply.item.colour is Colour.GREEN

    def test_previous_value_requires_better_items(self) -> None:
        """After a failed goal only strictly more valuable items qualify."""
        items = [
            item(diameter=80, colour=Colour.GREEN),
            item(diameter=60, colour=Colour.RED),
            item(diameter=20, colour=Colour.BLUE),
        ]
        reply = assess(ItemAssessmentRequest(items=items, previous_value=10))
        assert reply.item is not None
        assert reply.item.colour is Colour.BLUE
        assert not assess(ItemAssessmentRequest(items=items, previous_value=15)).found

    def test_zero_diameter_items_are_skipped(self) -> None:
        """An unrangeable item is skipped, not chosen, and does not crash."""
        reply = assess(ItemAssessmentRequest(items=[item(diameter=0), item(diameter=30)]))
        assert reply.item is not None
        assert reply.item.diameter == 30
        assert not assess(ItemAssessmentRequest(items=[item(diameter=0)])).found

    def test_custom_camera(self) -> None:
        """Focal length and diameter parameters scale the distance."""
        reply = assess(ItemAssessmentRequest(items=[item(diameter=50)]), Camera(focal_length=500.0, item_diameter=0.2))
        assert reply.distance == pytest.approx(2.0)

    @given(
        st.lists(
            st.builds(
                Item,
                x=st.integers(-2000, 2000),
                y=st.integers(-2000, 2000),
                diameter=st.integers(0, 2000),
                colour=st.sampled_from(list(Colour)),
                value=st.integers(0, 1000),
            ),
            max_size=30,
        ),
        st.integers(0, 1000),
        st.integers(0, 1000),
    )
    def test_any_request_gets_a_valid_reply(self, items: list[Item], previous: int, threshold: int) -> None:
        """Every valid request yields a valid reply whose item qualifies and is nearest."""
        reply = assess(ItemAssessmentRequest(items=items, previous_value=previous, value_threshold=threshold))
        qualifying = [
            i for i in items if i.diameter > 0 and i.value > threshold and (previous == 0 or i.value > previous)
        ]
        assert reply.found == bool(qualifying)
        if reply.found:
            assert reply.item is not None
            assert reply.item.diameter == max(i.diameter for i in qualifying)
