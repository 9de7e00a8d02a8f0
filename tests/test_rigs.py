"""Camera-rig geometry, without the simulator."""
import math

import numpy as np
import pytest

from gm_rl.envs.rigs import Orbit, check_image_size, check_rig, orbit_of, view_orbit


def test_orbit_roundtrip_and_target_on_table():
    eye = np.array([0.3, 0.0, 0.6])
    target = np.array([-0.1, 0.0, 0.1])
    orbit = orbit_of(eye, target - eye)
    assert orbit.target[2] == pytest.approx(0.0)  # the optical axis meets the table plane z = 0
    np.testing.assert_allclose(orbit.eye, eye, atol=1e-9)


def test_lateral_and_overhead_are_30_degrees_off_the_front():
    front = Orbit(target=np.zeros(3), radius=1.0, azimuth=0.0, elevation=math.radians(40))
    lateral, overhead = view_orbit(front, "lateral"), view_orbit(front, "overhead")
    to_front, to_lat, to_over = front.eye - front.target, lateral.eye - front.target, overhead.eye - front.target
    angle = lambda a, b: math.degrees(math.acos(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b)))
    assert lateral.elevation == front.elevation and lateral.radius == front.radius
    assert math.degrees(lateral.azimuth - front.azimuth) == pytest.approx(30)
    assert angle(to_front, to_over) == pytest.approx(30)
    assert angle(to_front, to_lat) > 20  # azimuth 30 at 40 degrees elevation is ~23 degrees of arc


def test_overhead_elevation_is_capped_below_vertical():
    front = Orbit(target=np.zeros(3), radius=1.0, azimuth=0.0, elevation=math.radians(75))
    assert math.degrees(view_orbit(front, "overhead").elevation) == pytest.approx(85)


@pytest.mark.parametrize("bad", [0, -3, (64, 0), (64,), "128", 12.5, True])
def test_bad_image_size_is_refused(bad):
    with pytest.raises(ValueError, match="image_size"):
        check_image_size(bad)


def test_image_size_forms():
    assert check_image_size(64) == (64, 64)
    assert check_image_size((48, 64)) == (48, 64)


def test_unknown_rig_names_the_known_ones():
    with pytest.raises(ValueError, match="three_view"):
        check_rig("four_view")
