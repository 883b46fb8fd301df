"""The paper's numbers (Sharma & Kroemer, CoRL 2020), typed in once: (F1, weighted F1) by split and model.

Table 1: sweeping (left) and food cutting (right); Table 2: unstacking, two splits; Table 3: unstacking
with different blocks in the test set; Table 4: ablations (losses of the relation encoder, and the
mean position / bounding box inputs to the sparse GNN); the appendix's unstacking table: 6, 7 -> 4.
Models are named as this package's plugins; the loss ablations by the relembed loss preset of the
encoder, with the relational model they were reported for.
"""

from __future__ import annotations

#: (task, split) -> {model: (F1, weighted F1)}; None where the paper reports N/A.
PAPER: dict[tuple[str, str], dict[str, tuple[float, float] | None]] = {
    ("sweep", "34-4"): {
        "resnet18": (0.934, 0.951),
        "resnet34": (0.934, 0.951),
        "vgg": (0.911, 0.948),
        "discrete_rel": (0.96, 0.96),
        "real2sim": (0.869, 0.871),
        "rn": (0.949, 0.970),
        "gnn": (0.921, 0.944),
    },
    ("sweep", "34-6"): {
        "resnet18": (0.802, 0.771),
        "resnet34": (0.823, 0.833),
        "vgg": (0.667, 0.481),
        "discrete_rel": (0.98, 0.98),
        "real2sim": (0.960, 0.960),
        "rn": (0.971, 0.981),
        "gnn": (0.948, 0.969),
    },
    ("sweep", "34-6diff"): {
        "resnet18": (0.695, 0.662),
        "resnet34": (0.692, 0.640),
        "vgg": (0.640, 0.601),
        "discrete_rel": (0.782, 0.801),
        "real2sim": (0.904, 0.912),
        "rn": (0.952, 0.952),
        "gnn": (0.952, 0.952),
    },
    ("cut", "01-2"): {
        "resnet18": (0.667, 0.741),
        "resnet34": (0.701, 0.741),
        "vgg": (0.720, 0.590),
        "discrete_rel": (0.38, 0.456),
        "real2sim": None,
        "rn": (0.649, 0.720),
        "gnn": (0.841, 0.804),
    },
    ("cut", "012-3"): {
        "resnet18": (0.844, 0.902),
        "resnet34": (0.777, 0.871),
        "vgg": (0.788, 0.842),
        "discrete_rel": (0.200, 0.658),
        "real2sim": None,
        "rn": (0.880, 0.935),
        "gnn": (0.921, 0.940),
    },
    ("cut", "012-4"): {
        "resnet18": (0.827, 0.866),
        "resnet34": (0.833, 0.868),
        "vgg": (0.720, 0.770),
        "discrete_rel": (0.400, 0.590),
        "real2sim": None,
        "rn": (0.929, 0.944),
        "gnn": (0.960, 0.960),
        "gnn@predictive-only": (0.72, 0.78),
        "gnn@no-contact-predictive": (0.72, 0.78),
        "gnn@contrastive-only": (0.828, 0.866),
    },
    ("unstack", "345-7"): {
        "resnet18": (0.741, 0.836),
        "resnet34": (0.712, 0.809),
        "vgg": (0.711, 0.804),
        "discrete_rel": (0.561, 0.655),
        "real2sim": (0.671, 0.732),
        "rn": (0.685, 0.775),
        "gnn": (0.825, 0.869),
        "gnn_sparse": (0.864, 0.898),
        "centroid": (0.681, 0.721),
        "centroid_box": (0.776, 0.816),
        "gnn_sparse@predictive-only": (0.802, 0.824),
        "gnn_sparse@no-contact-predictive": (0.775, 0.800),
        "gnn_sparse@contrastive-only": (0.835, 0.849),
        "gnn_sparse@position-only": (0.672, 0.759),
    },
    ("unstack", "3457-6"): {
        "resnet18": (0.770, 0.820),
        "resnet34": (0.769, 0.820),
        "vgg": (0.744, 0.818),
        "discrete_rel": (0.594, 0.617),
        "real2sim": (0.651, 0.717),
        "rn": (0.679, 0.771),
        "gnn": (0.819, 0.857),
        "gnn_sparse": (0.866, 0.894),
    },
    ("unstack", "345-diff"): {
        "resnet18": (0.695, 0.719),
        "resnet34": (0.714, 0.673),
        "vgg": (0.545, 0.665),
        "discrete_rel": (0.200, 0.355),
        "real2sim": (0.827, 0.817),
        "rn": (0.697, 0.736),
        "gnn": (0.923, 0.919),
        "gnn_sparse": (0.923, 0.919),
    },
    ("unstack", "67-4"): {
        "resnet18": (0.735, 0.765),
        "resnet34": (0.765, 0.784),
        "vgg": (0.688, 0.712),
        "discrete_rel": (0.647, 0.621),
        "real2sim": (0.89, 0.86),
        "rn": (0.74, 0.764),
        "gnn": (0.772, 0.798),
        "gnn_sparse": (0.824, 0.825),
    },
}

#: Where each split's numbers are printed in the paper.
TABLES: dict[tuple[str, str], str] = {
    ("sweep", "34-4"): "Table 1",
    ("sweep", "34-6"): "Table 1",
    ("sweep", "34-6diff"): "Table 1",
    ("cut", "01-2"): "Table 1",
    ("cut", "012-3"): "Table 1",
    ("cut", "012-4"): "Tables 1 and 4",
    ("unstack", "345-7"): "Tables 2 and 4",
    ("unstack", "3457-6"): "Table 2",
    ("unstack", "345-diff"): "Table 3",
    ("unstack", "67-4"): "appendix, unstacking 6, 7 -> 4",
}
