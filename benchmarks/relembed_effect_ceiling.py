"""How well can the effect head's targets be predicted at all? A reference for `relembed eval`'s head rows.

    python benchmarks/relembed_effect_ceiling.py --train-data train.mcap --held-data held.mcap

The effect head sees a pair's voxels and the action. This script gives a gradient-boosted regressor
(scikit-learn's HistGradientBoostingRegressor, one per output number) what the simulator itself was
given: both objects' kinds, sizes and poses, the centre distance and surface gap, and the action
(displacement, fixed/adaptive, which action of the set), with the referrant's offset in the action's
frame. It is trained on the training scenes and scored
on the held-out ones with `relembed.evaluation.effect_rmse`, the metric of the head's rows, next to
predicting zero and the commanded displacement. Its margin over "zero" is about what a model given the
exact inputs learns from that many scenes: a reference for the head's margins, which start from voxels
(orientation changes are mostly a few milliradians and go either way, so this margin is small). The
rotation's size (|delta rotation| [rad]) is scored as well.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from relembed.data import SceneTable, load_scenes
from relembed.evaluation import effect_rmse, trivial_effect_predictions
from relembed.models import ROTATION_UNIT
from relvox import Cuboid, Cylinder, Sphere

#: The primitive kinds, in the order of the one-hot feature.
KINDS = (Cuboid, Cylinder, Sphere)


def object_features(obj) -> list[float]:
    """Kind (one-hot), size (cuboid edges, or radius and height) [m], position [m] and rotation matrix."""
    shape = obj.shape
    if isinstance(shape, Cuboid):
        size = list(shape.size)
    elif isinstance(shape, Cylinder):
        size = [shape.radius, shape.height, 0.0]
    elif isinstance(shape, Sphere):
        size = [shape.radius, 0.0, 0.0]
    else:
        raise ValueError(f"this reference knows cuboids, cylinders and spheres, not {type(shape).__name__}")
    kind = [float(isinstance(shape, k)) for k in KINDS]
    return kind + size + list(obj.pose.position) + list(obj.pose.rotation.ravel())


def action_rows(table: SceneTable) -> np.ndarray:
    """(N * A, features) one row per action: both objects, distance, gap, the action and its index."""
    scenes = np.array(
        [
            object_features(a) + object_features(r) + [d, g]
            for a, r, d, g in zip(table.anchors, table.referrants, table.centre_distance, table.surface_gap, strict=True)
        ]
    )
    count, actions = table.actions.shape[:2]
    index = np.broadcast_to(np.eye(actions), (count, actions, actions))
    per_action = np.concatenate([np.repeat(scenes[:, None], actions, axis=1), table.actions, index], axis=-1)
    return per_action.reshape(count * actions, -1)


def anchor_rotations(table: SceneTable) -> np.ndarray:
    """(N, 3, 3) each anchor's rotation (anchor frame -> world)."""
    return np.stack([a.pose.rotation for a in table.anchors])


def action_frames(table: SceneTable) -> np.ndarray:
    """(N, A, 3, 3) rows: each action's horizontal direction (world), the horizontal axis across it, and up.

    The orientation change is fitted in this frame: a push tips the referrant about the axis across it,
    which trees, splitting on one feature at a time, cannot form from the world-frame displacement (in the
    world frame the same regressor gained a third as much over "zero"); the referrant's offset in this
    frame is given to it as well."""
    direction = np.einsum("nij,naj->nai", anchor_rotations(table), table.actions[..., :3].astype(np.float64))
    direction[..., 2] = 0.0
    length = np.linalg.norm(direction, axis=-1, keepdims=True)
    along = np.where(length > 1e-9, direction / np.maximum(length, 1e-12), np.array([1.0, 0.0, 0.0]))
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), along.shape)
    return np.stack([along, np.cross(up, along), up], axis=-2)


def offsets_in_action_frames(table: SceneTable, frames: np.ndarray) -> np.ndarray:
    """(N * A, 3) the referrant's offset from the anchor [m] in each action's frame (see action_frames)."""
    offsets = np.stack([r.pose.position - a.pose.position for a, r in zip(table.anchors, table.referrants, strict=True)])
    return np.einsum("naij,nj->nai", frames, offsets).reshape(-1, 3)


def fit_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, *, seed: int) -> np.ndarray:
    """One regressor per output column; (test rows, columns)."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    columns = []
    for column in range(y_train.shape[1]):
        model = HistGradientBoostingRegressor(max_iter=300, learning_rate=0.05, random_state=seed)
        columns.append(model.fit(x_train, y_train[:, column]).predict(x_test))
    return np.stack(columns, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train-data", type=Path, required=True, help="relsim dataset to fit on")
    parser.add_argument("--held-data", type=Path, required=True, help="relsim dataset to score on (another seed)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    start = time.perf_counter()
    train, held = load_scenes([args.train_data]), load_scenes([args.held_data])
    frames_train, frames_held = action_frames(train), action_frames(held)
    x_train = np.concatenate([action_rows(train), offsets_in_action_frames(train, frames_train)], axis=1)
    x_held = np.concatenate([action_rows(held), offsets_in_action_frames(held, frames_held)], axis=1)
    shape = held.kinds.shape
    # Targets in the head's own units: voxels, rad (effect_rmse converts the head's 0.01 rad), voxels.
    contact = train.contact.reshape(-1)
    predicted = np.zeros((x_held.shape[0], 9), dtype=np.float32)
    predicted[:, 0:3] = fit_predict(x_train, train.voxel_displacement.reshape(-1, 3), x_held, seed=args.seed)
    # The frames are world axes and the rotation vectors anchor-frame ones: R_a takes them to the world.
    turn_train = np.einsum("naij,njk,nak->nai", frames_train, anchor_rotations(train), train.rotation).reshape(-1, 3)
    turn_held = fit_predict(x_train, turn_train, x_held, seed=args.seed).reshape(*shape, 3)
    predicted[:, 3:6] = np.einsum("nkj,naik,nai->naj", anchor_rotations(held), frames_held, turn_held).reshape(-1, 3)
    # The contact mean is a target only where there is contact (as in the loss and the metric).
    predicted[:, 6:9] = fit_predict(x_train[contact], train.contact_mean.reshape(-1, 3)[contact], x_held, seed=args.seed)
    predicted[:, 3:6] /= ROTATION_UNIT  # effect_rmse reads the orientation in the head's unit (ROTATION_UNIT)
    regressor = predicted.reshape(*shape, 9)
    size_train = np.linalg.norm(train.rotation, axis=-1).reshape(-1, 1)
    size_held = np.linalg.norm(held.rotation, axis=-1).reshape(-1)
    size_predicted = fit_predict(x_train, size_train, x_held, seed=args.seed)[:, 0]
    seconds = time.perf_counter() - start

    columns = {"scene-parameter regressor": regressor, **trivial_effect_predictions(held)}
    scores = {name: effect_rmse(values, held) for name, values in columns.items()}
    print(f"train: {args.train_data} ({len(train):,} scenes), held-out: {args.held_data} ({len(held):,} scenes)")
    print("| target (held-out RMSE) | " + " | ".join(columns) + " |")
    print("| --- | " + " | ".join("---" for _ in columns) + " |")
    targets = {
        "voxel_displacement": "voxels",
        "orientation": "rad",
        "orientation_l1": "rad, mean L1",
        "contact_mean": "voxels",
    }
    for target, unit in targets.items():
        print(f"| {target} [{unit}] | " + " | ".join(f"{scores[name][target]:.5g}" for name in columns) + " |")
    rmse = lambda p: float(np.sqrt(((p - size_held) ** 2).mean()))  # noqa: E731
    print(f"| size of the rotation [rad] | {rmse(size_predicted):.5g} | - | {rmse(np.zeros_like(size_held)):.5g} |")
    print(
        f"(the size of the rotation predicted as the training mean: {rmse(np.full_like(size_held, size_train.mean())):.5g} rad)"
    )
    print(f"wall time {seconds:.0f} s")


if __name__ == "__main__":
    main()
