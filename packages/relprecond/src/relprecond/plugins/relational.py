"""Built-in plugin: the paper's relational precondition models and the baselines that share them.

- ``rn``: relation network over the frozen encoder's embeddings: RN(S) = g(sum_ij f(r_ij ++ r_ji)), f: FC 128,
  ReLU, FC 32; g: FC 16, ReLU, FC 1 (appendix, "Relational Network").
- ``gnn``: two graph layers (edge model FC 128, ReLU, FC; node model: the sum of incoming edges ++ the node,
  FC 128, ReLU, FC 128; sizes 256 -> 128 -> 128), edges starting as r(o_i, o_j); readout: sum of nodes ++ sum
  of edges (256) -> FC 64, ReLU, FC 1 (appendix, "Graph Neural Network").
- ``gnn_sparse``: the same, keeping only the edges between objects closer than 0.1 m (the smallest
  distance between the two sensed masks' voxel centres).
- ``discrete_rel``: DiscreteRel's 26-region one-hot relations in place of the embeddings, through the GNN
  with all edges ("we use it in exactly the similar way as a continuous relation").
- ``centroid`` and ``centroid_box``: the ablation of Table 4: each object's mean position (and its voxel
  bounding box) as node information of the sparse GNN, edges starting as the pair of their nodes'.

The nodes start from the objects' one-hot task labels (knife / food / distractor; remove / block; none
when sweeping): without them a model could not tell which block is to be removed. The models are plain
torch: the graphs have at most 7 nodes and 42 edges, so sums over edges are an ``index_add_`` and no
graph library earns its place.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from relprecond.hookspecs import hookimpl
from relprecond.inputs import SceneInputs
from relprecond.plugins import ModelContext
from relprecond.training import TorchEstimator, TrainOptions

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


def graph_batch(
    scenes: Sequence[SceneInputs], device: str, *, edges: str, nodes: str = "labels", sparse: bool = False
) -> GraphBatch:
    """The graphs of ``scenes``: every ordered pair of objects an edge (with ``sparse``, only the pairs
    closer than :data:`SPARSE_DISTANCE`), edge features from the input ``edges`` ("relations",
    "discrete", or "nodes": the two nodes' features), node features the task labels plus, with ``nodes``
    "centroids" or "boxes", that input."""
    node_rows, edge_rows, senders, receivers, node_graph, edge_graph, pairs = [], [], [], [], [], [], []
    offset = 0
    for graph, scene in enumerate(scenes):
        features = [scene.node_labels]
        if nodes in ("centroids", "boxes"):
            features.append(getattr(scene, nodes))
        node_features = np.concatenate(features, axis=1) if features else np.zeros((scene.objects, 0))
        node_rows.append(node_features)
        node_graph += [graph] * scene.objects
        for i in range(scene.objects):
            for j in range(scene.objects):
                if i == j or (sparse and scene.distances[i, j] >= SPARSE_DISTANCE):
                    continue
                if edges == "nodes":
                    edge_rows.append(np.concatenate([node_features[i], node_features[j]]))
                else:
                    edge_rows.append(getattr(scene, edges)[i, j])
                senders.append(offset + i)
                receivers.append(offset + j)
                edge_graph.append(graph)
                pairs.append((offset + i, offset + j))
        offset += scene.objects
    index = {pair: e for e, pair in enumerate(pairs)}
    reverse = [index.get((j, i), -1) for i, j in pairs]
    width = (
        len(edge_rows[0])
        if edge_rows
        else (scenes[0].relations.shape[-1] if edges == "relations" else 26 if edges == "discrete" else 2 * node_rows[0].shape[1])
    )

    def tensor(values: object, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.asarray(values), dtype=dtype, device=device)

    return GraphBatch(
        nodes=tensor(np.concatenate(node_rows)) if node_rows else torch.zeros(0, 0, device=device),
        edges=tensor(np.array(edge_rows).reshape(len(edge_rows), width)),
        senders=tensor(senders, torch.int64),
        receivers=tensor(receivers, torch.int64),
        reverse=tensor(reverse, torch.int64),
        node_graph=tensor(node_graph, torch.int64),
        edge_graph=tensor(edge_graph, torch.int64),
        graphs=len(scenes),
    )


def _sum_by(values: torch.Tensor, index: torch.Tensor, count: int) -> torch.Tensor:
    return torch.zeros(count, values.shape[1], dtype=values.dtype, device=values.device).index_add_(0, index, values)


def _mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, outputs))


class RelationNetwork(nn.Module):
    """g(sum_ij f(e_ij ++ e_ji)) over the ordered pairs (a pair whose reverse is missing pairs with zeros)."""

    def __init__(self, edge_size: int, node_size: int) -> None:
        super().__init__()
        # The nodes' labels enter f with the pair, so that the network can tell the knife from the food.
        self.f = _mlp(2 * edge_size + 2 * node_size, 128, 32)
        self.g = _mlp(32, 16, 1)

    def forward(self, batch: GraphBatch) -> torch.Tensor:
        backwards = torch.where(
            batch.reverse[:, None] >= 0, batch.edges[batch.reverse.clamp(min=0)], torch.zeros_like(batch.edges)
        )
        pair = torch.cat([batch.edges, backwards, batch.nodes[batch.senders], batch.nodes[batch.receivers]], dim=1)
        return self.g(_sum_by(torch.relu(self.f(pair)), batch.edge_graph, batch.graphs))[:, 0]


class GraphLayer(nn.Module):
    """Edge model f_edge(v_i, v_j, e_ij): FC 128, ReLU, FC; node model f_psi(v_i ++ sum of incoming edges):
    FC 128, ReLU, FC 128."""

    def __init__(self, node_size: int, edge_size: int, *, out: int = 128) -> None:
        super().__init__()
        self.edge = _mlp(2 * node_size + edge_size, 128, out)
        self.node = _mlp(node_size + out, 128, out)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, batch: GraphBatch) -> tuple[torch.Tensor, torch.Tensor]:
        edges = self.edge(torch.cat([nodes[batch.senders], nodes[batch.receivers], edges], dim=1))
        incoming = _sum_by(edges, batch.receivers, len(nodes))
        return self.node(torch.cat([nodes, incoming], dim=1)), edges


class GraphNetwork(nn.Module):
    """Two graph layers, then sum(nodes) ++ sum(edges) -> FC 64, ReLU, FC 1."""

    def __init__(self, edge_size: int, node_size: int) -> None:
        super().__init__()
        self.first = GraphLayer(node_size, edge_size)
        self.second = GraphLayer(128, 128)
        self.readout = _mlp(256, 64, 1)

    def forward(self, batch: GraphBatch) -> torch.Tensor:
        nodes, edges = self.first(batch.nodes, batch.edges, batch)
        nodes, edges = self.second(torch.relu(nodes), torch.relu(edges), batch)
        pooled = torch.cat([_sum_by(nodes, batch.node_graph, batch.graphs), _sum_by(edges, batch.edge_graph, batch.graphs)], 1)
        return self.readout(pooled)[:, 0]


def _options(context: ModelContext) -> TrainOptions:
    epochs, patience = {"paper": (200, 40), "quick": (120, 25)}.get(context.scale, (60, 15))
    return TrainOptions(epochs=epochs, patience=patience)


def _estimator(
    context: ModelContext, network: type[nn.Module], edge_size: int, node_size: int, **collate: object
) -> TorchEstimator:
    return TorchEstimator(
        lambda: network(edge_size, node_size),
        lambda scenes, device: graph_batch(scenes, device, **collate),
        _options(context),
        seed=context.seed,
        device=context.device,
    )


@hookimpl
def register_models(register) -> None:
    def labels(context: ModelContext) -> int:
        return len(context.label_names)

    register(
        "rn",
        lambda c: _estimator(c, RelationNetwork, c.embedding_size, labels(c), edges="relations"),
        consumes=("relations",),
        description="relation network over the frozen encoder's relation embeddings (paper: RN)",
    )
    register(
        "gnn",
        lambda c: _estimator(c, GraphNetwork, c.embedding_size, labels(c), edges="relations"),
        consumes=("relations",),
        description="two-layer GNN, edges = relation embeddings of every ordered pair (paper: GNN all edges)",
    )
    register(
        "gnn_sparse",
        lambda c: _estimator(c, GraphNetwork, c.embedding_size, labels(c), edges="relations", sparse=True),
        consumes=("relations", "distances"),
        description="the GNN with edges only between objects closer than 0.1 m (paper: GNN sparse edges)",
    )
    register(
        "discrete_rel",
        lambda c: _estimator(c, GraphNetwork, 26, labels(c), edges="discrete"),
        consumes=("discrete",),
        description="DiscreteRel: 26-region one-hot relations through the GNN (paper: DiscreteRel)",
    )
    register(
        "centroid",
        lambda c: _estimator(c, GraphNetwork, 2 * (labels(c) + 3), labels(c) + 3, edges="nodes", nodes="centroids", sparse=True),
        consumes=("centroids", "distances"),
        description="mean positions as node information of the sparse GNN (paper: Table 4 ablation)",
    )
    register(
        "centroid_box",
        lambda c: _estimator(c, GraphNetwork, 2 * (labels(c) + 9), labels(c) + 9, edges="nodes", nodes="boxes", sparse=True),
        consumes=("boxes", "distances"),
        description="mean positions and voxel bounding boxes in the sparse GNN (paper: Table 4 ablation)",
    )
