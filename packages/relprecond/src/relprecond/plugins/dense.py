"""Dense padded scene graphs and M relational networks stacked on them, for training many models at once.

A split's graphs are padded once to its largest node count N and edge count E; a batch is an index into
its scenes, and each model's real nodes and edges of its batch are packed to the front of its rows (padded
only across models). The stacked networks compute, for M models at once, the functions of
:class:`~relprecond.plugins.relational.GraphNetwork` and
:class:`~relprecond.plugins.relational.RelationNetwork` (docs/design/preconditions.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class DenseGraphs:
    """S scenes' graphs padded to N nodes and E edges: one-hot labels (S, N, L) float32, extra node
    features (S, N, X) and edge features (S, E, De) float64 before standardisation, local ``senders``,
    ``receivers`` and ``reverse`` (S, E) (reverse -1 where missing; padded edges join node 0 to itself),
    ``node_mask`` (S, N), ``edge_mask`` (S, E) of the real rows, and ``linked`` (S, N) the nodes the mean
    readout pools (those with an edge; in a graph with no edge at all, every node)."""

    labels: torch.Tensor
    extras: torch.Tensor
    edges: torch.Tensor
    senders: torch.Tensor
    receivers: torch.Tensor
    reverse: torch.Tensor
    node_mask: torch.Tensor
    edge_mask: torch.Tensor
    linked: torch.Tensor


def dense_graphs(graphs: Sequence[Any], device: str, *, nodes: int = 0, edges: int = 0) -> DenseGraphs:
    """The padded graphs of ``graphs`` (each with ``labels``, ``extras``, ``edges``, ``senders``,
    ``receivers``, ``reverse`` arrays, as :class:`~relprecond.plugins.relational.GraphCollate` makes
    them), padded to at least ``nodes`` nodes and ``edges`` edges."""
    count = len(graphs)
    size_n = max([nodes, 1, *(len(g.labels) for g in graphs)])
    size_e = max([edges, 1, *(len(g.senders) for g in graphs)])
    first = graphs[0]
    labels = np.zeros((count, size_n, first.labels.shape[1]), np.float32)
    extras = np.zeros((count, size_n, first.extras.shape[1]))
    edge_rows = np.zeros((count, size_e, first.edges.shape[1]))
    senders, receivers = np.zeros((count, size_e), np.int64), np.zeros((count, size_e), np.int64)
    reverse = np.full((count, size_e), -1, np.int64)
    node_mask, edge_mask = np.zeros((count, size_n), bool), np.zeros((count, size_e), bool)
    linked = np.zeros((count, size_n), bool)
    for s, graph in enumerate(graphs):
        n, e = len(graph.labels), len(graph.senders)
        labels[s, :n], extras[s, :n], edge_rows[s, :e] = graph.labels, graph.extras, graph.edges
        senders[s, :e], receivers[s, :e], reverse[s, :e] = graph.senders, graph.receivers, graph.reverse
        node_mask[s, :n], edge_mask[s, :e] = True, True
        linked[s, graph.senders], linked[s, graph.receivers] = True, True
        if not e:
            linked[s, :n] = True
    arrays = (labels, extras, edge_rows, senders, receivers, reverse, node_mask, edge_mask, linked)
    return DenseGraphs(*(torch.as_tensor(a, device=device) for a in arrays))


@dataclass(frozen=True)
class PackedBatch:
    """M models' batches of B scenes, each model's real nodes and edges packed to the front of its rows
    (the last row of each always padding): nodes (M, V, Dn) and edges (M, T, De) float32, ``senders`` and
    ``receivers`` (M, T) rows of the nodes (a padded edge joins the last, padded node), ``reverse`` (M, T)
    the row of the edge the other way (-1 when missing), ``node_graph`` (M, V) and ``edge_graph`` (M, T)
    the batch row of each (B for padding), ``pooled`` (M, V) 1 for the nodes the mean readout pools."""

    nodes: torch.Tensor
    edges: torch.Tensor
    senders: torch.Tensor
    receivers: torch.Tensor
    reverse: torch.Tensor
    node_graph: torch.Tensor
    edge_graph: torch.Tensor
    pooled: torch.Tensor
    graphs: int


def _rows(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(M, T, D): the rows ``index`` (M, T) of ``values`` (M, R, D)."""
    return torch.gather(values, 1, index[..., None].expand(*index.shape, values.shape[-1]))


def _packing(mask: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(source (M, W), position (M, R), real (M, W)) of the True entries of ``mask`` (M, R) packed to the
    front of each row: ``width`` W is the most of a row plus one, so that the last slot is padding in every
    row; ``source`` the entry of each slot, ``position`` the slot of each entry (W - 1 for a False one)."""
    counts = mask.sum(dim=1)
    position = torch.where(mask, mask.cumsum(dim=1) - 1, width - 1)
    entries = torch.arange(mask.shape[1], device=mask.device).expand_as(position)
    source = torch.zeros(len(mask), width, dtype=torch.long, device=mask.device).scatter_(1, position, entries)
    real = torch.arange(width, device=mask.device) < counts[:, None]
    return torch.where(real, source, 0), position, real


class StackedParameters:
    """The parameters of M modules of one architecture as one leaf tensor (M, P), so that an optimiser
    updates them in a few array operations; :meth:`views` gives each as (M, *shape)."""

    def __init__(self, modules: Sequence[nn.Module], device: str) -> None:
        template = modules[0].state_dict()
        self.shapes = {name: tuple(value.shape) for name, value in template.items()}
        self.sizes = [int(np.prod(shape)) for shape in self.shapes.values()]
        self.flat = torch.zeros(len(modules), sum(self.sizes), device=device)
        for slot, module in enumerate(modules):
            self.load(slot, module.state_dict())
        self.flat.requires_grad_(True)

    def views(self) -> dict[str, torch.Tensor]:
        """Every parameter as (M, *shape), a view of :attr:`flat`."""
        # One split, not a slice per parameter: its backward writes the gradient once, where each
        # slice's would fill a whole (M, P) tensor.
        pieces = self.flat.split(self.sizes, dim=1)
        return {
            name: piece.reshape(len(self.flat), *shape) for (name, shape), piece in zip(self.shapes.items(), pieces, strict=True)
        }

    def load(self, slot: int, state: dict[str, torch.Tensor]) -> None:
        """Set model ``slot`` to an ordinary module's ``state_dict``."""
        if set(state) != set(self.shapes):
            raise ValueError(f"the weights name {sorted(state)[:4]}..., not this stack's {sorted(self.shapes)[:4]}...")
        with torch.no_grad():
            self.flat[slot] = torch.cat([state[name].reshape(-1).to(self.flat) for name in self.shapes])

    def state_dict(self, slot: int) -> dict[str, torch.Tensor]:
        """Model ``slot``'s weights as the ordinary module's ``state_dict``."""
        return {name: value[slot].detach().clone() for name, value in self.views().items()}


def _linear(weights: dict[str, torch.Tensor], name: str, values: torch.Tensor) -> torch.Tensor:
    """nn.Linear ``name`` of every model on ``values`` (M, ..., in) -> (M, ..., out)."""
    weight, bias = weights[f"{name}.weight"], weights[f"{name}.bias"]
    # The row count in full, not -1: a task whose objects have no node features has an input width of 0.
    rows = values.reshape(len(values), math.prod(values.shape[1:-1]), values.shape[-1])
    return torch.baddbmm(bias[:, None], rows, weight.transpose(1, 2)).reshape(*values.shape[:-1], weight.shape[1])


def _mlp(weights: dict[str, torch.Tensor], name: str, values: torch.Tensor) -> torch.Tensor:
    """The FC, ReLU, FC ``nn.Sequential`` ``name`` (relational's ``_mlp``) of every model."""
    return _linear(weights, f"{name}.2", torch.relu(_linear(weights, f"{name}.0", values)))


def _first_edge_linear(
    weights: dict[str, torch.Tensor], name: str, nodes: torch.Tensor, edges: torch.Tensor, batch: PackedBatch
) -> torch.Tensor:
    """nn.Linear ``name`` of every model on [nodes[senders], nodes[receivers], edges] (M, T, 2 Dn + De): the
    nodes projected before they are gathered (V rows, not T, and no (M, T, 2 Dn) copy)."""
    weight, bias = weights[f"{name}.weight"], weights[f"{name}.bias"]
    size = nodes.shape[-1]
    sent = torch.bmm(nodes, weight[:, :, :size].transpose(1, 2))
    received = torch.bmm(nodes, weight[:, :, size : 2 * size].transpose(1, 2))
    own = torch.baddbmm(bias[:, None], edges, weight[:, :, 2 * size :].transpose(1, 2))
    return own + _rows(sent, batch.senders) + _rows(received, batch.receivers)


def _pool(
    values: torch.Tensor, graph: torch.Tensor, graphs: int, readout: str, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """(M, B, D) the sum (``readout`` "sum") or the mean of the rows of ``values`` (M, R, D) of each batch
    row ``graph`` (M, R) (B: padding, left out), ``weights`` (M, R) 0 or 1 leaving rows out of the mean;
    an empty mean is 0 (relational's ``_pool``)."""
    if weights is not None and readout == "mean":
        values = values * weights[..., None]
    total = torch.zeros(len(values), graphs + 1, values.shape[-1], dtype=values.dtype, device=values.device)
    total = total.scatter_add(1, graph[..., None].expand_as(values), values)[:, :graphs]
    if readout == "sum":
        return total
    weights = torch.ones(graph.shape, dtype=values.dtype, device=values.device) if weights is None else weights
    members = torch.zeros(len(values), graphs + 1, dtype=values.dtype, device=values.device).scatter_add(1, graph, weights)
    return total / members[:, :graphs, None].clamp(min=1.0)


# The stacked networks below compute the same functions as relational's GraphNetwork and RelationNetwork
# on purpose twice: the ragged ones predict (one scene at a time, bit-stable), these train many models on
# packed batches; tests/relprecond/test_stacked.py ties the two. Padded rows need no mask: they belong to
# the padded batch row B (or feed the padded last node), which no readout keeps.


class StackedGraphNetwork:
    """M :class:`~relprecond.plugins.relational.GraphNetwork` s (same sizes and readout) on a packed batch."""

    def __init__(self, modules: Sequence[nn.Module], device: str) -> None:
        self.readout = str(modules[0].readout)
        self.parameters = StackedParameters(modules, device)

    @staticmethod
    def _layer(
        w: dict[str, torch.Tensor], name: str, nodes: torch.Tensor, edges: torch.Tensor, batch: PackedBatch
    ) -> tuple[torch.Tensor, torch.Tensor]:
        edges = _linear(w, f"{name}.edge.2", torch.relu(_first_edge_linear(w, f"{name}.edge.0", nodes, edges, batch)))
        incoming = torch.zeros(*nodes.shape[:-1], edges.shape[-1], dtype=edges.dtype, device=edges.device)
        incoming = incoming.scatter_add(1, batch.receivers[..., None].expand_as(edges), edges)
        return _mlp(w, f"{name}.node", torch.cat([nodes, incoming], -1)), edges

    def __call__(self, batch: PackedBatch) -> torch.Tensor:
        """(M, B) logits."""
        w = self.parameters.views()
        nodes, edges = self._layer(w, "first", batch.nodes, batch.edges, batch)
        nodes, edges = self._layer(w, "second", torch.relu(nodes), torch.relu(edges), batch)
        pooled = torch.cat(
            [
                _pool(nodes, batch.node_graph, batch.graphs, self.readout, batch.pooled),
                _pool(edges, batch.edge_graph, batch.graphs, self.readout),
            ],
            -1,
        )
        return _mlp(w, "head", pooled)[..., 0]


class StackedRelationNetwork:
    """M :class:`~relprecond.plugins.relational.RelationNetwork` s (same sizes and readout) on a packed batch."""

    def __init__(self, modules: Sequence[nn.Module], device: str) -> None:
        self.readout = str(modules[0].readout)
        self.parameters = StackedParameters(modules, device)

    def __call__(self, batch: PackedBatch) -> torch.Tensor:
        """(M, B) logits."""
        w = self.parameters.views()
        backwards = torch.where((batch.reverse >= 0)[..., None], _rows(batch.edges, batch.reverse.clamp(min=0)), 0.0)
        pair = torch.cat([batch.edges, backwards, _rows(batch.nodes, batch.senders), _rows(batch.nodes, batch.receivers)], -1)
        pooled = _pool(torch.relu(_mlp(w, "f", pair)), batch.edge_graph, batch.graphs, self.readout)
        return _mlp(w, "g", pooled)[..., 0]


class DenseStack:
    """M relational models on one split's padded graphs: :meth:`logits` of batches given as indices.

    Each model's node and edge features are standardised by its scale once, here (M x S x E x De floats),
    not per batch.

    Args:
        network: the stacked network of the M models.
        graphs: the split's padded graphs.
        scales: the M models' input scales (FeatureScale-like, each with ``arrays()``), or None.
        node_edges: edges made of their two nodes' features.
    """

    def __init__(
        self,
        network: StackedGraphNetwork | StackedRelationNetwork,
        graphs: DenseGraphs,
        scales: Sequence[Any] | None,
        *,
        node_edges: bool,
    ) -> None:
        self.network, self.graphs, self.node_edges = network, graphs, node_edges
        #: (S,) each scene's real nodes and edges, on the host: they size the packed batches (:meth:`widths`).
        self.node_counts, self.edge_counts = (m.sum(dim=1).cpu().numpy() for m in (graphs.node_mask, graphs.edge_mask))
        self.parameters = network.parameters
        count = len(network.parameters.flat)
        extras, edges = graphs.extras[None].expand(count, -1, -1, -1), graphs.edges[None].expand(count, -1, -1, -1)
        if scales is not None:
            arrays = [scale.arrays() for scale in scales]
            scale = {name: torch.as_tensor(np.stack([a[name] for a in arrays]), dtype=torch.float64, device=extras.device)
                     for name in arrays[0]}  # fmt: skip
            # In float64 and then rounded, as the ragged batch standardises its numpy rows.
            extras = (extras - scale["node_mean"][:, None, None]) / scale["node_std"][:, None, None]
            edges = (edges - scale["edge_mean"][:, None, None]) / scale["edge_std"][:, None, None]
        nodes = torch.cat([graphs.labels[None].expand(count, -1, -1, -1), extras.float()], dim=-1)
        #: (M, S N, Dn) and (M, S E, De): every model's standardised rows of every scene.
        self.nodes = nodes.reshape(count, nodes.shape[1] * nodes.shape[2], nodes.shape[3]).contiguous()
        self.edges = edges.float().reshape(count, edges.shape[1] * edges.shape[2], edges.shape[3]).contiguous()

    def widths(self, index: np.ndarray, mask: np.ndarray | None = None) -> tuple[int, int]:
        """(nodes, edges) of a packed batch of the scenes ``index`` (M, B) on the host (``mask`` (M, B)
        their real ones): the most real nodes and edges of any model's batch, plus the padding slot."""
        real = np.ones(index.shape, bool) if mask is None else mask
        nodes = np.where(real, self.node_counts[index], 0).sum(axis=1)
        edges = np.where(real, self.edge_counts[index], 0).sum(axis=1)
        return int(nodes.max()) + 1, int(edges.max()) + 1

    def batch(self, index: torch.Tensor, mask: torch.Tensor | None = None, *, widths: tuple[int, int]) -> PackedBatch:
        """The packed batch of the scenes ``index`` (M, B) (model m's in row m; ``mask`` (M, B) its real ones)
        of :meth:`widths` ``widths``."""
        graphs = self.graphs
        count, size = index.shape
        nodes_per, edges_per = graphs.node_mask.shape[1], graphs.edge_mask.shape[1]
        node_mask, edge_mask = graphs.node_mask[index], graphs.edge_mask[index]
        if mask is not None:
            node_mask, edge_mask = node_mask & mask[..., None], edge_mask & mask[..., None]
        node_source, node_position, node_real = _packing(node_mask.reshape(count, -1), widths[0])
        edge_source, _, edge_real = _packing(edge_mask.reshape(count, -1), widths[1])
        node_row = index.gather(1, node_source // nodes_per) * nodes_per + node_source % nodes_per
        edge_of = edge_source // edges_per
        edge_row = index.gather(1, edge_of) * edges_per + edge_source % edges_per
        padding = node_source.shape[1] - 1  # the last node row, padding in every model's

        def node_of(local: torch.Tensor) -> torch.Tensor:
            return torch.where(edge_real, node_position.gather(1, edge_of * nodes_per + local.reshape(-1)[edge_row]), padding)

        nodes = _rows(self.nodes, node_row)
        senders, receivers = node_of(graphs.senders), node_of(graphs.receivers)
        if self.node_edges:
            edges = torch.cat([_rows(nodes, senders), _rows(nodes, receivers)], -1)
        else:
            edges = _rows(self.edges, edge_row)
        # The reverse edge's row: edges are packed in order, so that a scene's edge k sits k rows after its first.
        local = graphs.reverse.reshape(-1)[edge_row]
        slots = torch.arange(edge_row.shape[1], device=index.device)
        reverse = torch.where(edge_real & (local >= 0), slots + local - edge_source % edges_per, -1)
        return PackedBatch(
            nodes, edges, senders, receivers, reverse,
            torch.where(node_real, node_source // nodes_per, size), torch.where(edge_real, edge_of, size),
            (graphs.linked.reshape(-1)[node_row] & node_real).to(nodes.dtype), size,
        )  # fmt: skip

    def widest(self, size: int) -> tuple[int, int]:
        """(nodes, edges) widths that hold the packed batch of any ``size`` distinct scenes (as an epoch
        deals them): the ``size`` largest scenes' real nodes and edges, plus the padding slot (one shape
        for every step, which a CUDA graph of the step needs)."""
        nodes, edges = (int(np.sort(counts)[::-1][:size].sum()) + 1 for counts in (self.node_counts, self.edge_counts))
        return nodes, edges

    def logits(self, index: torch.Tensor, mask: torch.Tensor | None = None, *, widths: tuple[int, int]) -> torch.Tensor:
        """(M, B) logits of the scenes ``index`` (M, B) (model m's batch in row m; ``mask`` (M, B) its real
        scenes, the others computed as empty graphs) packed at ``widths`` (:meth:`widths` of the same two
        on the host, or :meth:`widest`): reading the sizes from a GPU would make the host wait for it at
        every step."""
        return self.network(self.batch(index, mask, widths=widths))
