"""The noisy multi-camera sensor: rendering against geometry, noise statistics, fusion against ground truth."""

import numpy as np
import pytest

from relvox import Cuboid, Knife, Pose, SceneObject, voxelize
from relvox.sensor import (
    NO_RETURN_ID,
    TABLE_ID,
    Camera,
    DepthNoise,
    Sensor,
    SensorConfig,
    default_rig,
    fuse,
    render,
    workspace_grid,
)

GRID = workspace_grid()


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def top_down_camera(height=1.0, size=64):
    return Camera.look_at((0.0, 0.0, height), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=size, height=size, fov_y_deg=40)


def test_render_matches_the_geometry():
    box = SceneObject(Cuboid((0.2, 0.2, 0.1)), Pose.from_xyz_yaw((0.0, 0.0, 0.05)))
    frames = render([box], [top_down_camera()])
    centre = frames.depth[0, 28:36, 28:36]
    np.testing.assert_allclose(centre, 0.9, atol=1e-5)  # camera at 1 m, box top at 0.1 m
    assert np.all(frames.ids[0, 28:36, 28:36] == 1)
    np.testing.assert_allclose(frames.incidence[0, 28:36, 28:36], 1.0, atol=0.01)
    corner = frames.depth[0, 0, 0]
    assert frames.ids[0, 0, 0] == TABLE_ID and corner == pytest.approx(1.0, abs=1e-5)  # z-depth of the table
    no_table = render([box], [top_down_camera()], table_height=None)
    assert no_table.ids[0, 0, 0] == NO_RETURN_ID and no_table.depth[0, 0, 0] == 0.0


def test_default_rig_surrounds_the_table():
    cameras = default_rig()
    assert len(cameras) == 5
    target = np.array([0.0, 0.0, 0.08])
    for camera in cameras:
        forward = camera.pose.rotation[:, 2]
        to_target = target - camera.pose.position
        assert np.dot(forward, to_target / np.linalg.norm(to_target)) == pytest.approx(1.0)
        column, row, z = camera.project(target[None])
        # The target projects onto the principal point, the corner of the four central pixels.
        assert abs(column[0] - camera.width // 2) <= 1 and abs(row[0] - camera.height // 2) <= 1
        assert z[0] == pytest.approx(0.9)


def test_depth_noise_follows_its_model():
    frames = render([SceneObject(Cuboid((0.02, 0.02, 0.02)), Pose.from_xyz_yaw((0.4, 0.4, 0.01)))], [top_down_camera(size=128)])
    noise = DepthNoise(grazing_cosine=0.0, edge_dropout=0.0, dropout=0.0, mask_bleed=0.0)
    noisy = noise.apply(frames, np.random.default_rng(0))
    table = frames.ids == TABLE_ID
    error = (noisy.depth - frames.depth)[table]
    expected = noise.sigma_base + noise.sigma_per_m2 * frames.depth[table] ** 2
    assert np.std(error / expected) == pytest.approx(1.0, abs=0.05)
    assert abs(np.mean(error)) < 1e-4
    assert np.array_equal(DepthNoise.at_level(0).apply(frames, np.random.default_rng(1)).depth, frames.depth)


def test_grazing_and_edge_pixels_go_missing():
    camera = Camera.look_at((1.2, 0.0, 0.12), (0.0, 0.0, 0.0), width=96, height=72, fov_y_deg=50)
    box = SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((0.0, 0.0, 0.05)))
    frames = render([box], [camera])
    noisy = DepthNoise(dropout=0.0, mask_bleed=0.0).apply(frames, np.random.default_rng(2))
    grazing = (frames.ids != NO_RETURN_ID) & (frames.incidence < 0.2)
    assert grazing.sum() > 100 and np.all(noisy.ids[grazing] == NO_RETURN_ID)
    assert (noisy.ids[~grazing & (frames.ids != NO_RETURN_ID)] != NO_RETURN_ID).mean() > 0.8
    with pytest.raises(ValueError, match="noise.dropout must be in"):
        DepthNoise(dropout=1.5)
    with pytest.raises(ValueError, match="noise.sigma_base"):
        DepthNoise(sigma_base=-0.1)


@pytest.mark.parametrize(("level", "bound"), [(0.0, 0.95), (1.0, 0.8)])
def test_isolated_box_is_recovered(level, bound):
    """At noise 0 the fused mask matches the ground truth to IoU >= 0.95 (measured 0.97-0.985 over random
    5-20 cm boxes); at the default noise IoU stays >= 0.8 (measured 0.84-0.95, the calibration error of
    the cameras costing most)."""
    rng = np.random.default_rng(30)
    for seed in range(3):
        size = rng.uniform(0.05, 0.2, 3)
        box = SceneObject(Cuboid(tuple(size)), Pose.from_xyz_yaw((*rng.uniform(-0.2, 0.2, 2), size[2] / 2), rng.uniform(-3, 3)))
        observation = Sensor(SensorConfig(noise=DepthNoise.at_level(level), seed=seed)).observe([box], GRID)
        assert iou(observation.masks[0], voxelize(box, GRID)) >= bound


def test_touching_objects_embed_into_each_other_and_separate_ones_do_not():
    def cross_embedding(gap):
        a = SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((-0.05 - gap / 2, 0.013, 0.05)))
        b = SceneObject(Cuboid((0.08, 0.12, 0.07)), Pose.from_xyz_yaw((0.04 + gap / 2, 0.0, 0.035)))
        sensed_a, sensed_b = Sensor(SensorConfig(seed=3)).observe([a, b], GRID).masks
        return int((sensed_a & voxelize(b, GRID)).sum() + (sensed_b & voxelize(a, GRID)).sum())

    assert cross_embedding(0.0) >= 20  # measured 50-66 over seeds: a contact face is seen by no camera
    assert cross_embedding(0.06) <= 2


def test_thin_blade_thins_out():
    knife = SceneObject(Knife(blade_size=(0.12, 0.003, 0.03)), Pose.from_xyz_yaw((0.02, -0.03, 0.06), 0.3))
    local = knife.pose.inverse().transform_points(GRID.voxel_centers().reshape(-1, 3)).reshape(*GRID.shape, 3)
    blade = local[..., 0] > 0.005
    truth = voxelize(knife, GRID, samples=4, fill_threshold=1 / 64)  # every voxel the blade touches
    sensed = Sensor(SensorConfig(seed=1)).observe([knife], GRID).masks[0]
    assert (sensed & blade).sum() < 0.6 * (truth & blade).sum()  # measured 15 of 60


def test_sensor_is_deterministic_per_seed():
    objects = [SceneObject(Cuboid((0.08, 0.1, 0.06)), Pose.from_xyz_yaw((0.1, 0.0, 0.03), 0.2))]
    first = Sensor(SensorConfig(seed=5)).observe(objects, GRID)
    second = Sensor(SensorConfig(seed=5)).observe(objects, GRID)
    other = Sensor(SensorConfig(seed=6)).observe(objects, GRID)
    assert np.array_equal(first.masks, second.masks) and np.array_equal(first.frames.depth, second.frames.depth)
    assert not np.array_equal(first.frames.depth, other.frames.depth)
    assert set(first.seconds) == {"render", "noise", "fuse"}


def test_the_gpu_fusion_gives_the_bits_of_the_numpy_one():
    """The fusion's torch path (what a CUDA sensor runs; here on torch's CPU, and on a GPU where one is)
    against numpy's: touching, stacked and turned blocks under the default noise, every output bit for bit."""
    torch = pytest.importorskip("torch")
    from relvox.sensor import fusion

    objects = [
        SceneObject(Cuboid((0.1, 0.06, 0.04)), Pose.from_xyz_yaw((0.0, 0.0, 0.02), 0.3)),
        SceneObject(Cuboid((0.08, 0.05, 0.03)), Pose.from_xyz_yaw((0.01, 0.01, 0.055), -0.2)),
        SceneObject(Cuboid((0.05, 0.05, 0.05)), Pose.from_xyz_yaw((0.1, 0.0, 0.025))),
        SceneObject(Cuboid((0.02, 0.15, 0.01)), Pose.from_xyz_yaw((-0.12, 0.05, 0.005), 1.0)),
    ]
    observation = Sensor(SensorConfig(seed=7)).observe(objects, GRID)
    expected = observation.fused
    assert all(mask.any() for mask in expected.masks)
    frames = observation.frames
    arrays = (
        GRID.frame.transform_points(GRID.voxel_centers().reshape(-1, 3)),
        frames.depth.reshape(len(frames.depth), -1).astype(np.float64),
        frames.ids.reshape(len(frames.ids), -1).astype(np.int32),
    )
    for device in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
        backend = fusion._torch_backend(torch, device)
        tensors = [torch.from_numpy(a).to(device) for a in arrays]
        fused = fusion._volume(backend, *tensors, observation.believed_cameras, 4, 0.015, 0.3)
        masks, tsdf, solid = (a.cpu().numpy() for a in fused)
        assert np.array_equal(masks.reshape(expected.masks.shape), expected.masks), device
        assert np.array_equal(solid.reshape(GRID.shape), expected.solid), device
        assert np.array_equal(tsdf.reshape(GRID.shape), expected.tsdf, equal_nan=True), device


def test_projection_follows_the_pinhole_model():
    camera = Camera.look_at((0.3, -0.2, 0.8), (0.0, 0.05, 0.0), width=320, height=240, fov_y_deg=50)
    points = np.random.default_rng(0).uniform(-0.3, 0.3, (500, 3))
    local = (points - camera.pose.position) @ camera.pose.rotation  # world -> camera frame
    column, row, z = camera.project(points)
    assert np.allclose(z, local[:, 2], rtol=0, atol=1e-12)
    assert np.array_equal(column, np.floor(camera.fx * local[:, 0] / local[:, 2] + camera.cx).astype(np.int64))
    assert np.array_equal(row, np.floor(camera.fy * local[:, 1] / local[:, 2] + camera.cy).astype(np.int64))
    behind = camera.project(np.array([[0.6, -0.4, 1.6]]))  # beyond the eye, away from the target
    assert behind[0][0] == -1 and behind[1][0] == -1 and behind[2][0] < 0


def test_bad_sensor_input():
    box = SceneObject(Cuboid((0.1, 0.1, 0.1)))
    frames = render([box], [top_down_camera()])
    with pytest.raises(ValueError, match="got 1 frames for 2 cameras"):
        fuse(frames, [top_down_camera()] * 2, GRID, num_objects=1)
    with pytest.raises(ValueError, match="needs at least one object"):
        render([], [top_down_camera()])
    with pytest.raises(ValueError, match="camera.eye and camera.target must differ"):
        Camera.look_at((0, 0, 1), (0, 0, 1))
    with pytest.raises(ValueError, match="camera.fx"):
        Camera(10, 10, 0.0, 1.0, 5, 5, Pose())
