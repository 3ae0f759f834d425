"""Camera rigs: the OpenLane-V2 presets, projection onto images and back onto the road, the OpenLane-V2
`sensor` format (extrinsic = camera -> ego), image changes that move K and seeded calibration jitter."""

from __future__ import annotations

import json

import numpy as np
import pytest

from topogpt.data.cameras.rig import (
    GROUND_Z,
    NATIVE_HW,
    SUBSET_A_FRONT_ROWS,
    CameraRig,
    camera_rig,
    invert_rigid,
    look_rotation,
)

A = camera_rig("openlanev2_A", scale=1 / 8)
B = camera_rig("openlanev2_B", scale=1 / 8)


def hfov(rig: CameraRig) -> np.ndarray:
    return np.degrees(2 * np.arctan(rig.hw[:, 1] / 2 / rig.intrinsics[:, 0, 0]))


def test_presets_follow_the_real_rigs():
    assert A.names[0] == "ring_front_center" and B.names[0] == "CAM_FRONT"  # front first, the data's order
    assert A.names[-2:] == ("ring_side_left", "ring_side_right")
    assert B.names == ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
    assert A.hw[0].tolist() == [256, 194]  # portrait front, 2048 x 1550 / 8
    assert (A.hw[1:] == [194, 256]).all() and (B.hw == [112, 200]).all()
    np.testing.assert_allclose(hfov(A)[0], 47.1, atol=0.2)
    np.testing.assert_allclose(hfov(A)[1:], 62.5, atol=0.3)
    np.testing.assert_allclose(hfov(B)[3], 89.3, atol=0.3)  # the wide back camera
    assert A.ground_z == GROUND_Z["openlanev2_A"] == -0.33 and B.ground_z == 0.0
    # full-resolution K is the table's, the scaled one a resize of it
    full = camera_rig("openlanev2_A")
    np.testing.assert_allclose(A.intrinsics[:, :2], full.intrinsics[:, :2] / 8)
    assert NATIVE_HW["ring_front_center"] == (2048, 1550) and NATIVE_HW["CAM_BACK"] == (900, 1600)


def test_rotations_use_opencv_axes():
    r = A.cam_to_ego[0, :3, :3]
    # the front camera's columns: camera x -> ego -y, camera y -> ego -z, camera z -> ego +x
    np.testing.assert_allclose(r, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    for rig in (A, B):
        rr = rig.cam_to_ego[:, :3, :3]
        np.testing.assert_allclose(np.einsum("sji,sjk->sik", rr, rr), np.broadcast_to(np.eye(3), rr.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(rr), 1.0)
    # a 3 degree downward pitch points the optical axis below the horizon; yaw +45 looks front-left
    fwd = look_rotation([45.0], [3.0])[0][:, 2]
    assert fwd[2] < 0 and fwd[0] > 0 and fwd[1] > 0
    np.testing.assert_allclose(
        invert_rigid(A.cam_to_ego) @ A.cam_to_ego, np.broadcast_to(np.eye(4), (7, 4, 4)), atol=1e-12
    )


@pytest.mark.parametrize("rig", [A, B], ids=["A", "B"])
def test_a_straight_lane_ahead_is_seen_by_the_front_camera_only(rig):
    x = np.linspace(5, 50, 46)
    lane = np.stack([x, np.zeros_like(x), np.full_like(x, rig.ground_z)], axis=1)
    pixels, depth, visible = rig.project(lane)
    front = 0
    seen = visible[front]
    assert seen[x >= 12].all()  # the near band below the field of view aside
    u, v = pixels[front, seen, 0], pixels[front, seen, 1]
    cx = rig.intrinsics[front, 0, 2]
    assert np.abs(u - cx).max() < 0.05 * rig.hw[front, 1]  # a vertical line near cx
    assert (np.diff(v) < 0).all()  # rising towards the horizon as x grows
    assert (v > rig.intrinsics[front, 1, 2] - 1).all()  # below the horizon row (cameras look level or down)
    rear = [i for i, n in enumerate(rig.names) if "rear" in n or "BACK" in n]
    assert not visible[rear].any() and (depth[rear] < 0).all()
    np.testing.assert_allclose(depth[front], x - rig.cam_to_ego[front, 0, 3], rtol=0.01)


@pytest.mark.parametrize("rig", [A, B], ids=["A", "B"])
def test_the_rig_sees_the_road_all_round(rig):
    gx, gy = np.meshgrid(np.linspace(-50, 50, 101), np.linspace(-25, 25, 51), indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, rig.ground_z)], axis=1)
    _, _, visible = rig.project(pts)
    count = visible.sum(axis=0)
    far = np.hypot(pts[:, 0] - 1.3, pts[:, 1]) > 12.0
    assert (count[far] >= 1).all()  # beyond the near band every road point is in some view
    assert (count >= 2).mean() > 0.02  # neighbouring views overlap
    near = np.hypot(pts[:, 0] - 1.3, pts[:, 1]) < 2.0
    assert (count[near] == 0).all()  # the unseen band right around the cameras


@pytest.mark.parametrize("rig", [A, B, A.jittered(3)], ids=["A", "B", "A-jittered"])
def test_ground_round_trip(rig):
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(-50, 50, 2000), rng.uniform(-25, 25, 2000), np.full(2000, rig.ground_z)], axis=1)
    pixels, _, visible = rig.project(pts)
    back, valid = rig.unproject_ground(np.nan_to_num(pixels))
    assert (valid[visible]).all()
    err = np.linalg.norm(back - pts[None], axis=-1)[visible]
    assert visible.sum() > 1000 and err.max() < 1e-6
    # pixels above the horizon never reach the road
    up = np.zeros((rig.num_cameras, 1, 2))
    up[:, 0] = rig.intrinsics[:, :2, 2] - [0, 0.45 * rig.hw[0, 0]]
    assert not rig.unproject_ground(up)[1][rig.cam_to_ego[:, 2, 2] > -0.01].any()


def test_scaling_and_cropping_move_pixels_like_the_image():
    pts = np.array([[20.0, 3.0, -0.33], [8.0, -1.0, -0.33], [30.0, 0.5, 1.0]])
    px, _, _ = A.project(pts)
    np.testing.assert_allclose(A.scaled(0.5).project(pts)[0], px * 0.5)
    top, bottom = (r // 8 for r in SUBSET_A_FRONT_ROWS)
    crop = A.cropped("ring_front_center", top, bottom)
    assert crop.hw[0].tolist() == [bottom - top, 194] and (crop.hw[1:] == A.hw[1:]).all()
    np.testing.assert_allclose(crop.project(pts)[0][0], px[0] - [0, top])
    np.testing.assert_allclose(crop.project(pts)[0][1:], px[1:])
    assert crop.padded_hw(32) == (224, 256)
    with pytest.raises(ValueError, match="ring_front_center.*inside"):
        A.cropped(0, 10, 400)


def test_openlanev2_sensor_round_trip_and_extrinsic_meaning():
    sensor = json.loads(json.dumps(B.to_openlanev2()))  # as stored in a frame JSON
    assert list(sensor) == list(B.names)
    back = CameraRig.from_openlanev2(sensor, hw=B.hw.tolist(), name="frame.json")
    np.testing.assert_allclose(back.cam_to_ego, B.cam_to_ego)
    np.testing.assert_allclose(back.intrinsics, B.intrinsics)
    # extrinsic is camera -> ego: the translation is the camera's position in the ego frame
    np.testing.assert_allclose(sensor["CAM_FRONT"]["extrinsic"]["translation"], [1.70, 0.02, 1.51])
    native = CameraRig.from_openlanev2(camera_rig("openlanev2_A").to_openlanev2())
    assert native.hw[0].tolist() == [2048, 1550]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda s: s["CAM_BACK"].pop("intrinsic"), r"frame.json: sensor.CAM_BACK: missing or malformed"),
        (lambda s: s["CAM_BACK"]["extrinsic"].update(translation=[1, 2]), r"CAM_BACK.extrinsic.translation: shape"),
        (lambda s: s["CAM_FRONT"]["extrinsic"].update(rotation=np.eye(3).__mul__(2).tolist()), "CAM_FRONT.*proper"),
        (lambda s: s["CAM_FRONT_LEFT"]["intrinsic"]["K"][0].__setitem__(0, 0.0), "CAM_FRONT_LEFT.*focal"),
        (lambda s: s["CAM_FRONT_LEFT"]["intrinsic"]["K"][1].__setitem__(2, float("nan")), "CAM_FRONT_LEFT.*finite"),
    ],
    ids=["no-intrinsic", "short-translation", "scaled-rotation", "zero-focal", "nan-K"],
)
def test_bad_sensor_entries_name_the_camera_and_field(change, match):
    sensor = json.loads(json.dumps(B.to_openlanev2()))
    change(sensor)
    with pytest.raises(ValueError, match=match):
        CameraRig.from_openlanev2(sensor, hw=B.hw.tolist(), name="frame.json")


def test_unknown_cameras_need_sizes_and_presets_need_known_names():
    sensor = {"cam0": B.to_openlanev2()["CAM_FRONT"]}
    with pytest.raises(ValueError, match="no native image size known for \\['cam0'\\]"):
        CameraRig.from_openlanev2(sensor)
    assert CameraRig.from_openlanev2(sensor, hw={"cam0": (90, 160)}).hw.tolist() == [[90, 160]]
    with pytest.raises(ValueError, match="unknown preset"):
        camera_rig("openlanev2_C")
    with pytest.raises(ValueError, match="camera names repeat"):
        CameraRig(("a", "a"), [[1, 1]] * 2, np.stack([np.eye(3)] * 2), np.stack([np.eye(4)] * 2))


def test_jitter_is_seeded_and_bounded():
    j1, j2, j3 = A.jittered(5), A.jittered(5), A.jittered(6)
    np.testing.assert_array_equal(j1.cam_to_ego, j2.cam_to_ego)
    assert not np.allclose(j1.cam_to_ego, j3.cam_to_ego)
    assert np.abs(j1.cam_to_ego[:, :3, 3] - A.cam_to_ego[:, :3, 3]).max() <= 0.02
    np.testing.assert_allclose(j1.intrinsics[:, 0, 0] / A.intrinsics[:, 0, 0], 1, atol=0.01)
    np.testing.assert_array_equal(j1.intrinsics[:, :2, 2], A.intrinsics[:, :2, 2])
    # the optical axes turn by at most the combined yaw and pitch bounds
    cosang = np.einsum("si,si->s", j1.cam_to_ego[:, :3, 2], A.cam_to_ego[:, :3, 2])
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() <= np.hypot(1.0, 0.5) + 1e-9
    # cameras stay level enough: jitter does not roll the horizon by more than the pitch bound
    assert np.abs(np.degrees(np.arcsin(j1.cam_to_ego[:, 2, 0]))).max() < 1.0
