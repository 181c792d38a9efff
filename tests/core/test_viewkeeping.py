"""Keeping a drone's robots in its image (services/core/viewkeeping.py)."""

import math

import numpy as np
import pytest

from skyherd.services.core.viewkeeping import KeepParams, correction, image_to_world

BOX = (-1.0, 1.0, -0.5, 0.5)
P = KeepParams(margin=0.05, gain=1.0, max_speed=1.5, max_height=30.0, nominal_height=20.0, climb_rate=0.5)


def test_inside_the_margin_nothing_moves():
    c = correction(np.array([0.0 + 0.0j, 0.5 + 0.2j]), BOX, 20.0, P)
    assert (c.vx, c.vy, c.climb, c.fits) == (0.0, 0.0, 0.0, True)


def test_overhang_moves_the_camera_towards_it_at_most_max_speed():
    # Margin 0.05 of the shorter side (1.0), followed from twice that: the room is x in [-0.9, 0.9].
    c = correction(np.array([0.95 + 0j, 0.0 + 0j]), BOX, 20.0, P)
    assert c.vx == pytest.approx(0.05 * 20.0) and c.vy == 0.0 and c.climb == 0.0
    c = correction(np.array([-0.2 - 0.6j]), BOX, 20.0, P)
    assert c.vy < 0 and math.hypot(c.vx, c.vy) == pytest.approx(1.5)  # capped


def test_too_wide_centres_and_climbs_to_the_limit():
    c = correction(np.array([-0.95 + 0j, 1.05 + 0j]), BOX, 20.0, P)
    assert c.vx == pytest.approx(0.05 * 20.0) and not c.fits and c.climb == pytest.approx(0.5)
    at_limit = correction(np.array([-0.95 + 0j, 1.05 + 0j]), BOX, 30.0, P)
    assert at_limit.climb == 0.0  # never above max_height
    # Plenty of room again: sinks back towards the planned height, not below it.
    assert correction(np.array([0.1 + 0j]), BOX, 25.0, P).climb == pytest.approx(-0.5)
    assert correction(np.array([0.1 + 0j]), BOX, 20.0, P).climb == 0.0
    assert correction(np.array([complex("nan")]), BOX, 22.0, P).climb == pytest.approx(-0.5)


def test_image_axes_in_the_world():
    # yaw 0: image +x is world +x, image +y is world -y (the ground seen mirrored).
    assert image_to_world(1.0, 0.0, 0.0) == pytest.approx((1.0, 0.0))
    assert image_to_world(0.0, 1.0, 0.0) == pytest.approx((0.0, -1.0))
    assert image_to_world(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, 1.0))
