"""Built-in plugin: the paper's relational precondition models and the baselines that share them.

``rn`` (relation network), ``gnn`` (two graph layers over every ordered pair's embedding), ``gnn_sparse``
(edges only between objects closer than 0.1 m), ``discrete_rel`` (DiscreteRel's 26-region one-hot edges)
and ``centroid`` / ``centroid_box`` (Table 4's ablation: positions as node information). Nodes start
from the task's one-hot labels. Architectures and readouts: docs/design/preconditions.md.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial

import numpy as np
import torch
from torch import nn

from relprecond import ModelSpec, hookimpl
from relprecond.config import READOUTS
from relprecond.inputs import SceneInputs
from relprecond.plugins import ModelContext
from relprecond.plugins.dense import DenseGraphs, DenseStack, StackedGraphNetwork, StackedRelationNetwork, dense_graphs
from relprecond.stacked import StackedEstimator
from relprecond.training import Collate, ScaledOptions, TrainOptions
from relvox import DISCRETE_REGIONS

#: Edges of the sparse GNN join objects whose masks are closer than this [m] (the paper's 0.1 m).
SPARSE_DISTANCE = 0.1


@dataclass
class GraphBatch:
    """Several scenes' graphs as one: nodes (V, Dn), directed edges (E, De) from ``senders`` to
    ``receivers``, ``reverse[e]`` the edge the other way (or -1), and the graph of every node and edge."""

    nodes: torch.Tensor
    edges: torch.Tensor
    senders: torch.Tensor
    receivers: torch.Tensor
    reverse: torch.Tensor
    node_graph: torch.Tensor
    edge_graph: torch.Tensor
    graphs: int


@dataclass(frozen=True)
class FeatureScale:
    """Standardisation of the inputs, fitted on a training split: (x - mean) / std of the edge features
    and of the nodes' features after their one-hot labels. A column constant on the training split is
    only centred (dividing by its zero spread would blow up a test scene where it is not constant)."""

    edge_mean: np.ndarray
    edge_std: np.ndarray
    node_mean: np.ndarray
    node_std: np.ndarray

    FLOOR = 1e-6

    @classmethod
    def fit(cls, graphs: Sequence[_SceneGraph]) -> FeatureScale:
        edges = np.concatenate([g.edges for g in graphs]) if graphs else np.zeros((0, 0))
        extras = np.concatenate([g.extras for g in graphs]) if graphs else np.zeros((0, 0))

        def moments(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            if len(rows) == 0:
                return np.zeros(rows.shape[1]), np.ones(rows.shape[1])
            spread = rows.std(axis=0)
            return rows.mean(axis=0), np.where(spread > cls.FLOOR, spread, 1.0)

        return cls(*moments(edges), *moments(extras))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"edge_mean": self.edge_mean, "edge_std": self.edge_std, "node_mean": self.node_mean, "node_std": self.node_std}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> FeatureScale:
        names = ("edge_mean", "edge_std", "node_mean", "node_std")
        missing = [name for name in names if name not in arrays]
        if missing:
            raise ValueError(f"the saved input scale lacks {', '.join(missing)}")
        return cls(*(np.asarray(arrays[name], np.float64) for name in names))


@dataclass(frozen=True)
class _SceneGraph:
    """One scene's graph before standardisation: one-hot labels (V, L), extra node features (V, X),
    edge features (E, De) (empty for edges made of the nodes), senders and receivers (E,), and the
    edge j -> i of every edge i -> j (E,) (-1 when the sparse graph lacks it)."""

    labels: np.ndarray
    extras: np.ndarray
    edges: np.ndarray
    senders: np.ndarray
    receivers: np.ndarray
    reverse: np.ndarray


def _scene_graph(scene: SceneInputs, *, edges: str, nodes: str, sparse: bool) -> _SceneGraph:
    distances = scene.distances
    if sparse and distances is None:
        raise ValueError("a sparse graph needs the distances input (consumes 'distances')")
    pairs = [
        (i, j)
        for i in range(scene.objects)
        for j in range(scene.objects)
        if i != j and not (sparse and distances is not None and distances[i, j] >= SPARSE_DISTANCE)
    ]
    senders = np.array([i for i, _ in pairs], dtype=np.int64)
    receivers = np.array([j for _, j in pairs], dtype=np.int64)
    extras = getattr(scene, nodes) if nodes in ("centroids", "boxes") else np.zeros((scene.objects, 0))
    if edges == "nodes":
        rows = np.zeros((len(pairs), 0))
    else:
        table = getattr(scene, edges)
        rows = table[senders, receivers] if pairs else np.zeros((0, table.shape[-1]))
    index = {pair: e for e, pair in enumerate(pairs)}
    reverse = np.array([index.get((j, i), -1) for i, j in pairs], dtype=np.int64)
    return _SceneGraph(
        np.asarray(scene.node_labels, np.float64),
        np.asarray(extras, np.float64),
        np.asarray(rows, np.float64),
        senders,
        receivers,
        reverse,
    )


def graph_batch(
    scenes: Sequence[SceneInputs],
    device: str,
    *,
    edges: str,
    nodes: str = "labels",
    sparse: bool = False,
    scale: FeatureScale | None = None,
    graphs: Sequence[_SceneGraph] | None = None,
) -> GraphBatch:
    """The graphs of ``scenes``: every ordered pair of objects an edge (with ``sparse``, only the pairs
    closer than :data:`SPARSE_DISTANCE`), edge features from the input ``edges`` ("relations",
    "discrete", or "nodes": the two nodes' features), node features the task labels plus, with ``nodes``
    "centroids" or "boxes", that input; standardised by ``scale`` (``graphs``: the scenes' graphs, made
    once by :class:`GraphCollate`)."""
    if graphs is None:
        graphs = [_scene_graph(s, edges=edges, nodes=nodes, sparse=sparse) for s in scenes]
    sizes = np.array([len(g.labels) for g in graphs])
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    extras = np.concatenate([g.extras for g in graphs])
    edge_rows = np.concatenate([g.edges for g in graphs])
    if scale is not None:
        extras = (extras - scale.node_mean) / scale.node_std
        edge_rows = (edge_rows - scale.edge_mean) / scale.edge_std
    node_rows = np.concatenate([np.concatenate([g.labels for g in graphs]), extras], axis=1)
    senders = np.concatenate([g.senders + o for g, o in zip(graphs, offsets, strict=True)])
    receivers = np.concatenate([g.receivers + o for g, o in zip(graphs, offsets, strict=True)])
    if edges == "nodes":
        edge_rows = np.concatenate([node_rows[senders], node_rows[receivers]], axis=1)
    counts = [len(g.senders) for g in graphs]
    edge_offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
    reverse = np.concatenate([np.where(g.reverse >= 0, g.reverse + o, -1) for g, o in zip(graphs, edge_offsets, strict=True)])
    edge_graph = np.repeat(np.arange(len(graphs)), counts)

    def tensor(values: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.as_tensor(values, dtype=dtype, device=device)

    return GraphBatch(
        nodes=tensor(node_rows),
        edges=tensor(edge_rows),
        senders=tensor(senders, torch.int64),
        receivers=tensor(receivers, torch.int64),
        reverse=tensor(reverse, torch.int64),
        node_graph=tensor(np.repeat(np.arange(len(graphs)), sizes), torch.int64),
        edge_graph=tensor(edge_graph, torch.int64),
        graphs=len(graphs),
    )


class GraphCollate:
    """Batches of graphs for training: each scene's graph is made once, and :meth:`fitted` gives the
    collate function of a run, standardised on that run's training scenes."""

    def __init__(self, *, edges: str, nodes: str = "labels", sparse: bool = False, standardise: bool = True) -> None:
        self.edges, self.nodes, self.sparse, self.standardise = edges, nodes, sparse, standardise
        self._graphs: dict[int, tuple[SceneInputs, _SceneGraph]] = {}

    def graph(self, scene: SceneInputs, *, remember: bool = True) -> _SceneGraph:
        """The scene's graph, made once (``remember``: kept for the next call, with the scene, so that its
        id stays its own; a saved model answering for new scenes keeps none of them)."""
        key = id(scene)
        if key in self._graphs:
            return self._graphs[key][1]
        graph = _scene_graph(scene, edges=self.edges, nodes=self.nodes, sparse=self.sparse)
        if remember:
            self._graphs[key] = (scene, graph)
        return graph

    def dense(self, scenes: Sequence[SceneInputs], device: str) -> DenseGraphs:
        """The scenes' graphs padded to one size, for the stacked trainer."""
        return dense_graphs([self.graph(s) for s in scenes], device)

    def stacked(
        self,
        network: type[StackedGraphNetwork] | type[StackedRelationNetwork],
        modules: Sequence[nn.Module],
        collates: Sequence[Collate],
        scenes: Sequence[SceneInputs],
        device: str,
    ) -> DenseStack:
        """``modules`` (of ``network``'s kind) stacked on the padded graphs of ``scenes``, each standardised
        by its collate's (a :class:`ScaledCollate`'s) scale."""
        scales = [c.scale for c in collates] if self.standardise else None  # type: ignore[attr-defined]
        return DenseStack(network(modules, device), self.dense(scenes, device), scales, node_edges=self.edges == "nodes")

    def fitted(self, train: Sequence[SceneInputs]) -> ScaledCollate:
        return ScaledCollate(self, FeatureScale.fit([self.graph(s) for s in train]) if self.standardise else None)

    def restored(self, arrays: dict[str, np.ndarray]) -> ScaledCollate:
        """The collate of a saved run (:meth:`ScaledCollate.arrays`); it remembers no scene."""
        return ScaledCollate(self, FeatureScale.from_arrays(arrays) if self.standardise else None, remember=False)


@dataclass(frozen=True)
class ScaledCollate:
    """The collate function of one run: its graphs standardised by the run's training scale."""

    graphs: GraphCollate
    scale: FeatureScale | None
    remember: bool = True

    def __call__(self, scenes: Sequence[SceneInputs], device: str) -> GraphBatch:
        made = self.graphs
        graphs = [made.graph(s, remember=self.remember) for s in scenes]
        return graph_batch(scenes, device, edges=made.edges, nodes=made.nodes, scale=self.scale, graphs=graphs)

    def arrays(self) -> dict[str, np.ndarray]:
        """What a saved model keeps of the collate: the scale's means and spreads."""
        return self.scale.arrays() if self.scale is not None else {}


def _sum_by(values: torch.Tensor, index: torch.Tensor, count: int) -> torch.Tensor:
    return torch.zeros(count, values.shape[1], dtype=values.dtype, device=values.device).index_add_(0, index, values)


def _pool(
    values: torch.Tensor, index: torch.Tensor, count: int, readout: str, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """(count, D) the sum (``readout`` "sum") or mean ("mean") of the rows of each group ``index``;
    ``weights`` (rows,) 0 or 1 leaves rows out of the mean."""
    if readout == "sum":
        return _sum_by(values, index, count)
    weights = torch.ones(len(values), dtype=values.dtype, device=values.device) if weights is None else weights
    total = _sum_by(values * weights[:, None], index, count)
    members = _sum_by(weights[:, None], index, count)
    return total / members.clamp(min=1.0)


def _mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, outputs))


def _readout(value: str) -> str:
    if value not in READOUTS:
        raise ValueError(f"readout must be one of {', '.join(READOUTS)}, got {value!r}")
    return value


@dataclass(frozen=True)
class RelationNetworkConfig:
    """The relation network: f: FC ``pair_hidden``, ReLU, FC ``pair_out``; g: FC ``head_hidden``, ReLU, FC 1."""

    pair_hidden: int = 128
    pair_out: int = 32
    head_hidden: int = 16
    readout: str = "mean"


@dataclass(frozen=True)
class GraphNetworkConfig:
    """The GNN: two graph layers (edge and node models FC, ReLU, FC of ``hidden``), then FC ``head_hidden``, ReLU, FC 1."""

    hidden: int = 128
    head_hidden: int = 64
    readout: str = "mean"


class RelationNetwork(nn.Module):
    """g(pool_ij f(e_ij ++ e_ji)) over the ordered pairs (a pair whose reverse is missing pairs with zeros)."""

    def __init__(self, edge_size: int, node_size: int, config: RelationNetworkConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else RelationNetworkConfig()
        self.readout = _readout(config.readout)
        # The nodes' labels enter f with the pair, so that the network can tell the knife from the food.
        self.f = _mlp(2 * edge_size + 2 * node_size, config.pair_hidden, config.pair_out)
        self.g = _mlp(config.pair_out, config.head_hidden, 1)

    def forward(self, batch: GraphBatch) -> torch.Tensor:
        backwards = torch.where(
            batch.reverse[:, None] >= 0, batch.edges[batch.reverse.clamp(min=0)], torch.zeros_like(batch.edges)
        )
        pair = torch.cat([batch.edges, backwards, batch.nodes[batch.senders], batch.nodes[batch.receivers]], dim=1)
        return self.g(_pool(torch.relu(self.f(pair)), batch.edge_graph, batch.graphs, self.readout))[:, 0]


class GraphLayer(nn.Module):
    """Edge model f_edge(v_i, v_j, e_ij): FC, ReLU, FC; node model f_psi(v_i ++ sum of incoming edges): FC, ReLU, FC."""

    def __init__(self, node_size: int, edge_size: int, *, hidden: int = 128, out: int = 128) -> None:
        super().__init__()
        self.edge = _mlp(2 * node_size + edge_size, hidden, out)
        self.node = _mlp(node_size + out, hidden, out)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, batch: GraphBatch) -> tuple[torch.Tensor, torch.Tensor]:
        edges = self.edge(torch.cat([nodes[batch.senders], nodes[batch.receivers], edges], dim=1))
        incoming = _sum_by(edges, batch.receivers, len(nodes))
        return self.node(torch.cat([nodes, incoming], dim=1)), edges


class GraphNetwork(nn.Module):
    """Two graph layers, then pool(nodes) ++ pool(edges) -> FC, ReLU, FC 1."""

    def __init__(self, edge_size: int, node_size: int, config: GraphNetworkConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else GraphNetworkConfig()
        self.readout = _readout(config.readout)
        self.first = GraphLayer(node_size, edge_size, hidden=config.hidden, out=config.hidden)
        self.second = GraphLayer(config.hidden, config.hidden, hidden=config.hidden, out=config.hidden)
        self.head = _mlp(2 * config.hidden, config.head_hidden, 1)

    def forward(self, batch: GraphBatch) -> torch.Tensor:
        nodes, edges = self.first(batch.nodes, batch.edges, batch)
        nodes, edges = self.second(torch.relu(nodes), torch.relu(edges), batch)
        weights = None
        if self.readout == "mean":
            # Nodes with an edge; in a graph with no edge at all, every node.
            linked = torch.zeros(len(nodes), dtype=nodes.dtype, device=nodes.device)
            linked[batch.senders] = 1.0
            linked[batch.receivers] = 1.0
            any_edge = _sum_by(linked[:, None], batch.node_graph, batch.graphs)[:, 0] > 0
            weights = torch.where(any_edge[batch.node_graph], linked, torch.ones_like(linked))
        pooled = torch.cat(
            [
                _pool(nodes, batch.node_graph, batch.graphs, self.readout, weights),
                _pool(edges, batch.edge_graph, batch.graphs, self.readout),
            ],
            dim=1,
        )
        return self.head(pooled)[:, 0]


#: The RN and GNN training at each scale (the shared loop's grid {1e-3, 3e-4} x {8}).
GRAPH_TRAINING = ScaledOptions(
    paper=TrainOptions(epochs=200, patience=40, folds=5),
    quick=TrainOptions(epochs=120, patience=25, folds=3),
    demo=TrainOptions(epochs=60, patience=15, folds=3),
)
#: Node features besides the one-hot labels, per kind of node information (inputs.py: centroids (N, 3),
#: boxes (N, 9)).
NODE_EXTRAS = {"labels": 0, "centroids": 3, "boxes": 9}


@dataclass(frozen=True, kw_only=True)
class GraphModelConfig:
    """A built-in relational model: its network, how its graph is made and how it is trained.

    Attributes:
        network: "rn" (:class:`RelationNetwork`) or "gnn" (:class:`GraphNetwork`).
        edges: the edge features ("relations", "discrete", or "nodes": the two nodes' features).
        nodes: node information besides the labels ("labels": none; "centroids"; "boxes").
        sparse: keep only the edges between objects closer than :data:`SPARSE_DISTANCE`.
        relation_network, graph_network: the layer sizes of the network (its readout is the run's,
            :attr:`ModelContext.readout`).
        training: the training options at each scale.
    """

    network: str
    edges: str
    nodes: str = "labels"
    sparse: bool = False
    relation_network: RelationNetworkConfig = RelationNetworkConfig()
    graph_network: GraphNetworkConfig = GraphNetworkConfig()
    training: ScaledOptions = GRAPH_TRAINING

    def sizes(self, context: ModelContext) -> tuple[int, int]:
        """(edge size, node size) of the network's input."""
        node = len(context.label_names) + NODE_EXTRAS[self.nodes]
        edge = {"relations": context.embedding_size or 0, "discrete": len(DISCRETE_REGIONS), "nodes": 2 * node}[self.edges]
        return edge, node

    def estimator(self, context: ModelContext) -> StackedEstimator:
        edge_size, node_size = self.sizes(context)
        build: Callable[[], nn.Module]
        if self.network == "rn":
            build = partial(RelationNetwork, edge_size, node_size, replace(self.relation_network, readout=context.readout))
        else:
            build = partial(GraphNetwork, edge_size, node_size, replace(self.graph_network, readout=context.readout))
        collate = GraphCollate(edges=self.edges, nodes=self.nodes, sparse=self.sparse)
        network = StackedRelationNetwork if self.network == "rn" else StackedGraphNetwork
        return StackedEstimator(
            build,
            self.training.at(context.scale),
            stack=partial(collate.stacked, network),
            seed=context.seed,
            device=context.device,
            prepare=collate.fitted,
            restore_collate=collate.restored,
        )


#: The built-in relational models.
MODELS = (
    ModelSpec(
        name="rn",
        factory=GraphModelConfig(network="rn", edges="relations").estimator,
        consumes=("relations",),
        description="relation network over the frozen encoder's relation embeddings (paper: RN)",
    ),
    ModelSpec(
        name="gnn",
        factory=GraphModelConfig(network="gnn", edges="relations").estimator,
        consumes=("relations",),
        description="two-layer GNN, edges = relation embeddings of every ordered pair (paper: GNN all edges)",
    ),
    ModelSpec(
        name="gnn_sparse",
        factory=GraphModelConfig(network="gnn", edges="relations", sparse=True).estimator,
        consumes=("relations", "distances"),
        description="the GNN with edges only between objects closer than 0.1 m (paper: GNN sparse edges)",
    ),
    ModelSpec(
        name="discrete_rel",
        factory=GraphModelConfig(network="gnn", edges="discrete").estimator,
        consumes=("discrete",),
        description="DiscreteRel: 26-region one-hot relations through the GNN (paper: DiscreteRel)",
    ),
    ModelSpec(
        name="centroid",
        factory=GraphModelConfig(network="gnn", edges="nodes", nodes="centroids", sparse=True).estimator,
        consumes=("centroids", "distances"),
        description="mean positions as node information of the sparse GNN (paper: Table 4 ablation)",
    ),
    ModelSpec(
        name="centroid_box",
        factory=GraphModelConfig(network="gnn", edges="nodes", nodes="boxes", sparse=True).estimator,
        consumes=("boxes", "distances"),
        description="mean positions and voxel bounding boxes in the sparse GNN (paper: Table 4 ablation)",
    ),
)


@hookimpl
def relprecond_models() -> tuple[ModelSpec, ...]:
    return MODELS
