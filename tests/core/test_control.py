import numpy as np
import pytest
from numpy.testing import assert_allclose

from skyherd.services.core.control import Gains, control_law, goal_offset, heading_from_motion, polar_errors
from skyherd.services.core.frames import image_heading_to_plan, image_to_plan, plan_heading_to_image, wrap_angle
from skyherd.sim.camera import CameraPose, heading_to_image, project
from skyherd.sim.kinematics import step_unicycle


def test_polar_errors_match_the_papers_plan_frame_definitions(rng):
    p = rng.uniform(-1, 1, (50, 2))
    g = rng.uniform(-1, 1, (50, 2))
    h = rng.uniform(-np.pi, np.pi, 50)
    rho, psi, alpha = polar_errors(p.view(complex).ravel(), g.view(complex).ravel(), h)
    q, qg = image_to_plan(p), image_to_plan(g)
    phi = image_heading_to_plan(h)
    psi_ref = np.arctan2(-(q[:, 0] - qg[:, 0]), q[:, 1] - qg[:, 1])  # eq. (12)
    assert_allclose(rho, np.hypot(*(q - qg).T))  # eq. (11)
    assert_allclose(wrap_angle(psi - psi_ref), 0, atol=1e-12)
    assert_allclose(wrap_angle(alpha - (phi - psi_ref)), 0, atol=1e-12)  # eq. (10)
    rho2, beta = goal_offset(p.view(complex).ravel(), g.view(complex).ravel(), h)
    assert_allclose(rho2, rho)
    assert_allclose(wrap_angle(beta - (alpha - np.pi)), 0, atol=1e-12)


def test_heading_conversions_are_inverse(rng):
    h = rng.uniform(-np.pi, np.pi, 20)
    assert_allclose(wrap_angle(plan_heading_to_image(image_heading_to_plan(h)) - h), 0, atol=1e-12)


def _one_robot(law: str, heading0: float, duration: float = 30.0, dt: float = 0.01, k_v: float = 0.5):
    """One robot driven to a fixed goal through the image of a static camera; returns the final
    distance (m). ``law`` is "printed" (eq. 13 with its printed signs) or "ours"."""
    cam = CameraPose(1.0, -2.0, 0.6, 10.0)
    goal_world = np.array([[0.0, 0.0]])
    goal = project(goal_world, cam).view(complex).ravel()
    pose = np.array([[3.0, 4.0, heading0]])
    gains = Gains(k_v=k_v, k_omega=1.5, v_max=1e9, omega_max=1e9, goal_deadband_m=0.0)
    for _ in range(int(duration / dt)):
        z = project(pose[:, :2], cam).view(complex).ravel()
        h = heading_to_image(pose[:, 2], cam)
        if law == "ours":
            rho, beta = goal_offset(z, goal, h)
            v, w = control_law(rho, beta, cam.height, gains)
        else:
            rho, _, alpha = polar_errors(z, goal, h)
            v, w = -gains.k_v * cam.height * rho, -gains.k_omega * (alpha - np.pi)
        pose = step_unicycle(pose, v, w, dt)
        if not np.isfinite(pose).all() or np.abs(pose[:, :2]).max() > 1e8:
            break
    return float(np.hypot(*(pose[0, :2] - goal_world[0])))


@pytest.mark.parametrize("heading_deg", range(-180, 180, 15))
def test_one_robot_converges_from_every_initial_heading(heading_deg):
    assert _one_robot("ours", np.radians(heading_deg)) < 1e-4


def test_printed_signs_diverge():
    """The design card's pitfall: eq. (13) as printed drives the robot away (to ~1e7 m)."""
    assert _one_robot("printed", 0.3) > 1e5


def test_control_law_units_and_deadband():
    g = Gains(k_v=0.4, k_omega=1.0, goal_deadband_m=0.05)
    v, w = control_law(np.array([0.1, 0.001]), np.array([0.5, 0.5]), 20.0, g)
    assert v[0] == pytest.approx(0.4 * 2.0)  # k_v times metres (0.1 image units at 20 m)
    assert w[0] == pytest.approx(-0.5)
    assert v[1] == 0 and w[1] == 0  # 2 cm from the goal: inside the 5 cm dead-band
    # Hysteresis: a parked robot at 8 cm stays parked; an active one at 8 cm drives.
    v, _ = control_law(np.array([0.004, 0.004]), np.zeros(2), 20.0, g, parked=np.array([True, False]))
    assert v[0] == 0 and v[1] > 0


def test_heading_from_motion_unknown_until_moved():
    prev = np.array([0 + 0j, 0 + 0j, np.nan])
    now = np.array([0.001 + 0j, 0.05j, 0.1])
    h = heading_from_motion(prev, now, min_step=0.01)
    assert np.isnan(h[0]) and np.isnan(h[2])
    assert h[1] == pytest.approx(np.pi / 2)
