"""Several cameras tied through the robots they see in common (services/core/multicam.py)."""

import numpy as np
import pytest

from skyherd.services.core.formation import ControllerParams, FormationController, Hold
from skyherd.services.core.multicam import (LinkParams, MultiCameraController, Responsibility, build_mosaic,
                                            depth_in_view, fit_link)
from skyherd.sim.camera import CameraPose, Intrinsics, heading_to_image, project

INTR = Intrinsics()
BOX = INTR.view_box()


def seen(ground: np.ndarray, cam: CameraPose) -> np.ndarray:
    """Complex calibrated points of ``ground`` robots, NaN outside the image."""
    p = project(ground, cam)
    z = p[:, 0] + 1j * p[:, 1]
    inside = INTR.in_view(INTR.to_pixels(p))
    return np.where(inside, z, complex("nan"))


ROW = np.column_stack([np.linspace(-28.0, 28.0, 15), np.tile([-1.0, 1.0, 0.0], 5)])
CAMS = [CameraPose(-16.0, 0.0, 0.3, 20.0), CameraPose(0.0, 1.0, -0.2, 22.0), CameraPose(16.0, 0.0, 2.9, 18.0)]


def test_link_recovers_the_similarity_between_two_images():
    za, zb = seen(ROW, CAMS[0]), seen(ROW, CAMS[1])
    both = np.isfinite(za) & np.isfinite(zb)
    assert both.sum() >= 3
    lk = fit_link(za, zb, 20.0, 22.0)
    assert lk is not None and lk.shared == both.sum()
    assert abs(lk.A) == pytest.approx(22.0 / 20.0)  # the heights' ratio
    # It maps every robot b sees onto where a would see it, in a's image or beyond.
    zb_all = project(ROW, CAMS[1]) @ [1, 1j]
    za_all = project(ROW, CAMS[0]) @ [1, 1j]
    assert np.abs(lk.A * zb_all + lk.t - za_all).max() < 1e-9


def test_link_refused_when_the_views_do_not_tie():
    za, zb = seen(ROW, CAMS[0]), seen(ROW, CAMS[1])
    one = np.where(np.arange(15) == np.flatnonzero(np.isfinite(za) & np.isfinite(zb))[0], zb, complex("nan"))
    assert fit_link(za, one, 20.0, 22.0) is None  # one robot in common fixes nothing
    assert fit_link(za, zb, 20.0, 40.0) is None  # the heights say another scale: refused
    swapped = zb.copy()
    i, j = np.flatnonzero(np.isfinite(za) & np.isfinite(zb))[:2]
    swapped[[i, j]] = swapped[[j, i]]  # one camera mixed up two ids
    assert fit_link(za, swapped, 20.0, 22.0, params=LinkParams(residual_m=0.3)) is None


def test_mosaic_chains_three_views_into_the_first():
    z = [seen(ROW, c) for c in CAMS]
    assert not (np.isfinite(z[0]) & np.isfinite(z[2])).any()  # the outer two never meet
    m = build_mosaic(z, [c.height for c in CAMS])
    assert len(m.components) == 1 and m.components[0].cameras == (0, 1, 2)
    assert m.components[0].ref == 1  # the middle one: one link from each end, no map chains two
    assert (m.owner == 0).all()
    # Every robot, even those only an outer camera sees, lands where the middle one would see it.
    truth = project(ROW, CAMS[1]) @ [1, 1j]
    assert np.abs(m.points[0] - truth).max() < 1e-9
    # Headings are carried by the maps' rotations: a robot's heading is one direction.
    heads = [heading_to_image(np.full(15, 0.4), c) for c in CAMS]
    m = build_mosaic(z, [c.height for c in CAMS], [np.where(np.isfinite(zc), h, np.nan) for zc, h in zip(z, heads)])
    fused = m.heading[0]
    assert np.abs(np.angle(np.exp(1j * (fused - heads[1])))).max() < 1e-9


def test_views_split_without_two_robots_in_common():
    z = [seen(ROW, c) for c in CAMS[:2]]
    shared = np.flatnonzero(np.isfinite(z[0]) & np.isfinite(z[1]))
    z[1][shared[1:]] = np.nan  # camera 1 loses all but one shared robot
    m = build_mosaic(z, [20.0, 22.0])
    assert [c.cameras for c in m.components] == [(0,), (1,)]
    counts = [int(np.isfinite(p).sum()) for p in m.points]
    big = int(np.argmax(counts))
    assert m.owner[shared[0]] == big  # seen by both: commanded by the part that sees more
    assert ((m.owner >= 0) == (np.isfinite(z[0]) | np.isfinite(z[1]))).all()


def test_depth_and_responsibility_with_hysteresis_and_memory():
    assert depth_in_view(np.array([0j]), (-1, 1, -1, 1))[0] == pytest.approx(1.0)
    assert depth_in_view(np.array([1 + 0j]), (-1, 1, -1, 1))[0] == pytest.approx(0.0)
    duty = Responsibility(1, [(-1, 1, -1, 1), (0, 2, -1, 1)])
    nan = complex("nan")
    # On the seam (x = 0.5 in a, x = 0.5 in b's frame too: equal depth) it stays where it was.
    assert duty.update([np.array([0.2 + 0j]), np.array([0.2 + 0j])], 0.03)[0] == 0
    assert duty.update([np.array([0.5 + 0j]), np.array([0.6 + 0j])], 0.03)[0] == 0  # b only slightly deeper
    assert duty.update([np.array([nan]), np.array([0.6 + 0j])], 0.03)[0] == 0  # a lost one frame: no handover
    assert duty.handovers == 0
    assert duty.update([np.array([0.9 + 0j]), np.array([1.0 + 0j])], 0.03)[0] == 1  # b clearly deeper
    assert duty.handovers == 1
    assert duty.update([np.array([nan]), np.array([nan])], 1.0)[0] == -1  # nobody sees it any more


def params() -> ControllerParams:
    return ControllerParams()


TARGET_GROUND = np.column_stack([np.linspace(-28.0, 28.0, 15), np.zeros(15)])
TARGET_CAM = CameraPose(0.0, 0.0, 0.0, 60.0)


def test_one_command_per_robot_and_nothing_for_the_unseen():
    target = project(TARGET_GROUND, TARGET_CAM)
    ground = ROW.copy()
    ground[14] = [60.0, 0.0]  # out of every view
    z = [seen(ground, c) for c in CAMS]
    mctl = MultiCameraController(target, 60.0, params(), 3, [BOX] * 3)
    pts = [np.column_stack([zc.real, zc.imag]) for zc in z]
    out = mctl.tick(pts, [c.height for c in CAMS], None, 1 / 30)
    assert out.status[14] == Hold.NOT_DETECTED and out.v[14] == 0 and out.omega[14] == 0 and out.unseen[14]
    assert (out.owner_ref[:14] == 1).all()
    # The same as one controller on the fused points in the middle camera's frame: one virtual camera.
    fused = out.mosaic.points[0]
    ref = FormationController(target, 60.0, params())
    res = ref.tick(np.column_stack([fused.real, fused.imag]), CAMS[1].height, None, 1 / 30)
    assert np.allclose(out.v, res.v) and np.allclose(out.omega, res.omega)
    # Goals shown in each camera are that camera's view of the same ground goals.
    A, t = out.mosaic.components[0].maps[2]
    assert np.allclose(out.goals[2][:14] * A + t, res.goals_c[:14])


def test_links_carried_by_the_cameras_own_motion_when_no_robot_is_shared():
    z = [seen(ROW, c) for c in CAMS[:2]]
    mctl = MultiCameraController(project(ROW, TARGET_CAM), 60.0, params(), 2, [BOX] * 2)
    pts = lambda zs: [np.column_stack([q.real, q.imag]) for q in zs]  # noqa: E731
    mctl.tick(pts(z), [20.0, 22.0], None, 1 / 30, [(1 + 0j, 0j), (1 + 0j, 0j)])
    # Both drones move; the robots they shared leave camera 1's detections this frame.
    moved = [CameraPose(-15.5, 0.2, 0.32, 20.0), CameraPose(0.4, 1.1, -0.15, 22.0)]
    motion = []
    for before, after in zip(CAMS[:2], moved):
        probe = np.array([[0.0, 0.0], [5.0, 1.0]])
        a, b = project(probe, before) @ [1, 1j], project(probe, after) @ [1, 1j]
        A = (b[1] - b[0]) / (a[1] - a[0])
        motion.append((A, b[0] - A * a[0]))
    z2 = [seen(ROW, c) for c in moved]
    z2[1][np.isfinite(z2[0])] = np.nan
    out = mctl.tick(pts(z2), [20.0, 22.0], None, 1 / 30, motion)
    assert out.mosaic.components[0].cameras == (0, 1)  # still tied, by the carried link
    A, t = out.mosaic.components[0].maps[1]
    truth = project(ROW, moved[0]) @ [1, 1j]
    assert np.abs(A * (project(ROW, moved[1]) @ [1, 1j]) + t - truth).max() < 1e-6
    # ... for hold_s only: without shared robots for longer the views part.
    for _ in range(40):
        out = mctl.tick(pts(z2), [20.0, 22.0], None, 1 / 30, [(1 + 0j, 0j), (1 + 0j, 0j)])
    assert len(out.mosaic.components) == 2


def test_a_drone_keeps_its_own_robots_and_only_the_deepest_shared_ones():
    # Camera 0 spans x in [-1, 1], camera 1 (in its own image) too; they share robots 2..7.
    n = 8
    a = np.array([-0.8, -0.6, 0.1, 0.3, 0.5, 0.7, 0.9, 0.95]) + 0j
    b = np.array([np.nan, np.nan, -0.9, -0.7, -0.5, -0.3, -0.1, -0.05]) + 0j
    duty = Responsibility(n, [(-1, 1, -1, 1)] * 2)
    duty.update([a, b], 0.03)
    kept = duty.kept([a, b], 0, ties=4)
    answered = duty.answer == 0
    assert np.flatnonzero(answered).tolist() == [0, 1, 2, 3, 4]  # deepest in its image (4: a tie, kept)
    # Of the shared robots (2..7) the four deepest in its image tie the views: 2..5. The ones at its
    # edge (6, 7) would drag it towards the other camera.
    assert np.flatnonzero(kept).tolist() == [0, 1, 2, 3, 4, 5]


def test_sightings_of_untracked_robots_reach_the_filter_in_the_reference_frame():
    """A robot no gate has a track for yet, sighted by camera 2 beside robot 13: the virtual
    camera's filter keeps clear of it where camera 2 saw it, mapped into the reference image."""
    target = project(TARGET_GROUND, TARGET_CAM)
    ground = ROW.copy()
    ground[14] = [60.0, 0.0]  # out of every view: no track anywhere
    z = [seen(ground, c) for c in CAMS]
    pts = [np.column_stack([zc.real, zc.imag]) for zc in z]
    heads = [np.where(np.isfinite(zc), heading_to_image(np.zeros(15), c), np.nan) for zc, c in zip(z, CAMS)]
    sighting = project((ROW[13] + [0.9, 0.3])[None, :], CAMS[2])  # where camera 2 saw an untracked robot
    untracked = [None, None, sighting]
    out = MultiCameraController(target, 60.0, params(), 3, [BOX] * 3).tick(
        pts, [c.height for c in CAMS], heads, 1 / 30, untracked=untracked)
    plain = MultiCameraController(target, 60.0, params(), 3, [BOX] * 3).tick(pts, [c.height for c in CAMS], heads, 1 / 30)
    assert not np.allclose(out.v, plain.v)  # the sighting is in some robot's way
    A, t = out.mosaic.components[0].maps[2]
    s = A * (sighting[0, 0] + 1j * sighting[0, 1]) + t
    fused = out.mosaic.points[0]
    ref = FormationController(target, 60.0, params()).tick(np.column_stack([fused.real, fused.imag]), CAMS[1].height,
                                                          out.mosaic.heading[0], 1 / 30,
                                                          untracked=np.array([[s.real, s.imag]]))
    assert np.allclose(out.v, ref.v) and np.allclose(out.omega, ref.omega)



def test_a_robot_in_view_of_one_camera_is_no_obstacle_to_itself_untracked_in_another():
    """Found by the review of the untracked sightings: camera 2 reporting robot 8 untracked
    (seen there every other frame) while camera 1 tracks it made robot 8 an obstacle to itself,
    pushed off at v_max frame after frame. A sighting of a robot the component sees is dropped;
    one of a robot seen nowhere is kept."""
    target = project(TARGET_GROUND, TARGET_CAM)
    ground = ROW.copy()
    ground[14] = [60.0, 0.0]  # out of every view
    z = [seen(ground, c) for c in CAMS]
    z[2][8] = np.nan  # not usable through camera 2 this frame
    pts = [np.column_stack([zc.real, zc.imag]) for zc in z]
    heads = [np.where(np.isfinite(zc), heading_to_image(np.zeros(15), c), np.nan) for zc, c in zip(z, CAMS)]
    near_8 = project(ground[8:9] + [0.45, 0.3], CAMS[2])  # camera 2's view of it, its calibration a little off

    def tick(ids):
        mctl = MultiCameraController(target, 60.0, params(), 3, [BOX] * 3)
        untracked = None if ids is None else [None, None, near_8]
        return mctl.tick(pts, [c.height for c in CAMS], heads, 1 / 30, untracked=untracked,
                         untracked_ids=None if ids is None else [None, None, np.array(ids)])

    plain, itself, other = tick(None), tick([8]), tick([14])
    assert np.allclose(itself.v, plain.v) and np.allclose(itself.omega, plain.omega)
    assert not np.allclose(other.v, plain.v)  # robot 14 could be standing there: kept


def test_a_controller_idle_for_some_frames_is_told_how_long_it_was():
    """Found by a review: a component's controller unused for a few frames (under stale_s) was
    reused with one frame's dt, its clock, timers and its last frame 0.2 s older than it knew."""
    target = project(TARGET_GROUND, TARGET_CAM)
    z = [seen(ROW, c) for c in CAMS]
    pts = [np.column_stack([zc.real, zc.imag]) for zc in z]
    none = [np.full_like(p, np.nan) for p in pts]
    heads = [np.where(np.isfinite(zc), heading_to_image(np.zeros(15), c), np.nan) for zc, c in zip(z, CAMS)]
    mctl = MultiCameraController(target, 60.0, params(), 3, [BOX] * 3)
    hs = [c.height for c in CAMS]
    mctl.tick(pts, hs, heads, 1 / 30)
    ref = next(iter(mctl._ctl))  # the one component's reference camera
    start = mctl._ctl[ref]._clock
    for _ in range(6):  # nothing seen for 0.2 s
        mctl.tick(none, hs, [np.full(15, np.nan)] * 3, 1 / 30)
    mctl.tick(pts, hs, heads, 1 / 30)
    assert mctl._ctl[ref]._clock - start == pytest.approx(7 / 30)
    for _ in range(40):  # unused past stale_s (1 s): a new controller, whose first frame is one frame
        mctl.tick(none, hs, [np.full(15, np.nan)] * 3, 1 / 30)
    mctl.tick(pts, hs, heads, 1 / 30)
    assert mctl._ctl[ref]._clock == pytest.approx(1 / 30)
