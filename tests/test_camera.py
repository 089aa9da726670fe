import numpy as np
import pytest

from kukapick.envs import DETECTOR_CAMERA, OBSERVER_CAMERA, Camera


def camera_eye_and_forward(camera):
    view = np.array(camera.view_matrix).reshape(4, 4, order="F")
    forward = -view[2, :3]  # OpenGL cameras look down their -z axis
    return camera.eye_m, forward


@pytest.mark.parametrize("camera", [DETECTOR_CAMERA, OBSERVER_CAMERA], ids=["detector", "observer"])
def test_segmentation_contains_target_and_depth_is_metres(make_env, camera):
    env = make_env()
    _, info = env.reset(seed=0)
    small = camera.resized(160, 120)
    assert small.size_px == (160, 120)
    frame = env.unwrapped.render_camera_frame(small)
    target_id = env.unwrapped.task.target_id
    mask = frame.segmentation == target_id
    assert mask.sum() > 5
    eye, forward = camera_eye_and_forward(small)
    expected_depth = float(np.dot(info["target_position"] - eye, forward))
    # The visible surface is nearer than the centre of mass by at most the object's size.
    assert expected_depth - 0.08 < np.median(frame.depth_m[mask]) < expected_depth + 0.01
    assert frame.depth_m.min() >= small.near_m - 1e-4 and frame.depth_m.max() <= small.far_m + 1e-3


def test_camera_rejects_bad_size():
    with pytest.raises(ValueError, match="size"):
        Camera(target_m=(0, 0, 0), distance_m=1.0, yaw_deg=0, pitch_deg=-30, width=0, height=10)


def test_back_projection_recovers_a_known_point_exactly():
    point = np.array([0.61, 0.12, -0.15])
    u, v = DETECTOR_CAMERA.project(point)
    assert 0 < u < DETECTOR_CAMERA.width and 0 < v < DETECTOR_CAMERA.height
    np.testing.assert_allclose(DETECTOR_CAMERA.back_project_to_plane(u, v, point[2]), point, atol=1e-9)


def test_back_projection_with_depth_inverts_projection():
    points = np.array([[0.61, 0.12, -0.15], [0.3, -0.2, 0.25], [0.9, 0.3, 0.0]])
    view = np.array(OBSERVER_CAMERA.view_matrix).reshape(4, 4, order="F")
    depth_m = -(points @ view[:3, :3].T + view[:3, 3])[:, 2]  # along the optical axis, as rendered
    u, v = np.array([OBSERVER_CAMERA.project(point) for point in points]).T
    np.testing.assert_allclose(OBSERVER_CAMERA.back_project(u, v, depth_m), points, atol=1e-6)


def test_projection_matches_the_rendered_segmentation(make_env):
    env = make_env()
    _, info = env.reset(seed=0)
    frame = env.unwrapped.render_camera_frame(DETECTOR_CAMERA)
    rows, cols = np.nonzero(frame.segmentation == env.unwrapped.task.target_id)
    u, v = DETECTOR_CAMERA.project(info["target_position"])
    assert cols.min() <= u <= cols.max() + 1 and rows.min() <= v <= rows.max() + 1
