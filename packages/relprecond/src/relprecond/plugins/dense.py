"""Dense padded scene graphs and M relational networks stacked on them, for training many models at once.

A split's graphs are padded once to its largest node count N and edge count E (features, local senders
and receivers, masks); a batch is an index into its scenes. The stacked networks compute, for M models
at once, the functions of :class:`~relprecond.plugins.relational.GraphNetwork` and
:class:`~relprecond.plugins.relational.RelationNetwork` (docs/design/preconditions.md).
"""

from __future__ import annotations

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
    and ``node_mask`` (S, N), ``edge_mask`` (S, E) of the real rows."""

    labels: torch.Tensor
    extras: torch.Tensor
    edges: torch.Tensor
    senders: torch.Tensor
    receivers: torch.Tensor
    reverse: torch.Tensor
    node_mask: torch.Tensor
    edge_mask: torch.Tensor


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
    for s, graph in enumerate(graphs):
        n, e = len(graph.labels), len(graph.senders)
        labels[s, :n], extras[s, :n], edge_rows[s, :e] = graph.labels, graph.extras, graph.edges
        senders[s, :e], receivers[s, :e], reverse[s, :e] = graph.senders, graph.receivers, graph.reverse
        node_mask[s, :n], edge_mask[s, :e] = True, True
    return DenseGraphs(*(torch.as_tensor(a, device=device) for a in (labels, extras, edge_rows, senders, receivers, reverse)),
                       torch.as_tensor(node_mask, device=device), torch.as_tensor(edge_mask, device=device))  # fmt: skip


@dataclass(frozen=True)
class DenseBatch:
    """M models' batches of B scenes: nodes (M, B, N, Dn) and edges (M, B, E, De) float32 (padded rows
    zero), ``senders``, ``receivers``, ``reverse`` (M, B, E), ``node_mask`` (M, B, N), ``edge_mask`` (M, B, E)."""

    nodes: torch.Tensor
    edges: torch.Tensor
    senders: torch.Tensor
    receivers: torch.Tensor
    reverse: torch.Tensor
    node_mask: torch.Tensor
    edge_mask: torch.Tensor


def _gather_rows(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(M, B, E, D): the rows ``index`` (M, B, E) of ``values`` (M, B, N, D) along its third axis."""
    return torch.gather(values, 2, index[..., None].expand(*index.shape, values.shape[-1]))


def dense_batch(
    graphs: DenseGraphs, index: torch.Tensor, scales: dict[str, torch.Tensor] | None, *, node_edges: bool
) -> DenseBatch:
    """The batch of scenes ``index`` (M, B) of ``graphs``, model m's standardised by its scale
    (``scales``: "edge_mean", "edge_std" (M, De), "node_mean", "node_std" (M, X) float64, or None);
    ``node_edges``: each edge's features are its two nodes' (the "nodes" edges)."""
    node_mask, edge_mask = graphs.node_mask[index], graphs.edge_mask[index]
    extras, edges = graphs.extras[index], graphs.edges[index]
    if scales is not None:
        # In float64 and then rounded, as the ragged batch standardises its numpy rows.
        extras = (extras - scales["node_mean"][:, None, None]) / scales["node_std"][:, None, None]
        edges = (edges - scales["edge_mean"][:, None, None]) / scales["edge_std"][:, None, None]
    nodes = torch.cat([graphs.labels[index], extras.float()], dim=-1)
    nodes = torch.where(node_mask[..., None], nodes, 0.0)
    senders, receivers = graphs.senders[index], graphs.receivers[index]
    if node_edges:
        edges = torch.cat([_gather_rows(nodes, senders), _gather_rows(nodes, receivers)], dim=-1)
    edges = torch.where(edge_mask[..., None], edges.float(), 0.0)
    return DenseBatch(nodes, edges, senders, receivers, graphs.reverse[index], node_mask, edge_mask)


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
    rows = values.reshape(len(values), -1, values.shape[-1])
    return torch.baddbmm(bias[:, None], rows, weight.transpose(1, 2)).reshape(*values.shape[:-1], weight.shape[1])


def _mlp(weights: dict[str, torch.Tensor], name: str, values: torch.Tensor) -> torch.Tensor:
    """The FC, ReLU, FC ``nn.Sequential`` ``name`` (relational's ``_mlp``) of every model."""
    return _linear(weights, f"{name}.2", torch.relu(_linear(weights, f"{name}.0", values)))


def _masked_pool(values: torch.Tensor, weights: torch.Tensor, readout: str) -> torch.Tensor:
    """(M, B, D) the sum (``readout`` "sum") or the mean of the rows of ``values`` (M, B, R, D) weighted 0 or 1
    by ``weights`` (M, B, R); an empty mean is 0 (relational's ``_pool``)."""
    total = (torch.where(weights[..., None] > 0, values, 0.0)).sum(dim=2)
    if readout == "sum":
        return total
    return total / weights.sum(dim=2)[..., None].clamp(min=1.0)


# The stacked networks below compute the same functions as relational's GraphNetwork and RelationNetwork
# on purpose twice: the ragged ones predict (one scene at a time, bit-stable), these train many models on
# padded batches; tests/relprecond/test_stacked.py ties the two.


class StackedGraphNetwork:
    """M :class:`~relprecond.plugins.relational.GraphNetwork` s (same sizes and readout) on a dense batch."""

    def __init__(self, modules: Sequence[nn.Module], device: str) -> None:
        self.readout = str(modules[0].readout)
        self.parameters = StackedParameters(modules, device)

    @staticmethod
    def _layer(
        w: dict[str, torch.Tensor], name: str, nodes: torch.Tensor, edges: torch.Tensor, batch: DenseBatch
    ) -> tuple[torch.Tensor, torch.Tensor]:
        edges = _mlp(
            w, f"{name}.edge", torch.cat([_gather_rows(nodes, batch.senders), _gather_rows(nodes, batch.receivers), edges], -1)
        )
        edges = torch.where(batch.edge_mask[..., None], edges, 0.0)
        incoming = torch.zeros(*nodes.shape[:-1], edges.shape[-1], dtype=edges.dtype, device=edges.device)
        incoming = incoming.scatter_add(2, batch.receivers[..., None].expand_as(edges), edges)
        return _mlp(w, f"{name}.node", torch.cat([nodes, incoming], -1)), edges

    def __call__(self, batch: DenseBatch) -> torch.Tensor:
        """(M, B) logits."""
        w = self.parameters.views()
        nodes, edges = self._layer(w, "first", batch.nodes, batch.edges, batch)
        nodes, edges = self._layer(w, "second", torch.relu(nodes), torch.relu(edges), batch)
        node_weights = batch.node_mask.to(nodes.dtype)
        if self.readout == "mean":
            # Nodes with an edge; in a graph with no edge at all, every node.
            edge_weights = batch.edge_mask.to(nodes.dtype)
            linked = torch.zeros_like(node_weights).scatter_add(2, batch.senders, edge_weights)
            linked = linked.scatter_add(2, batch.receivers, edge_weights) > 0
            node_weights = torch.where(batch.edge_mask.any(dim=2, keepdim=True), linked, batch.node_mask).to(nodes.dtype)
        pooled = torch.cat(
            [_masked_pool(nodes, node_weights, self.readout), _masked_pool(edges, batch.edge_mask.to(nodes.dtype), self.readout)],
            -1,
        )
        return _mlp(w, "head", pooled)[..., 0]


class StackedRelationNetwork:
    """M :class:`~relprecond.plugins.relational.RelationNetwork` s (same sizes and readout) on a dense batch."""

    def __init__(self, modules: Sequence[nn.Module], device: str) -> None:
        self.readout = str(modules[0].readout)
        self.parameters = StackedParameters(modules, device)

    def __call__(self, batch: DenseBatch) -> torch.Tensor:
        """(M, B) logits."""
        w = self.parameters.views()
        backwards = torch.where((batch.reverse >= 0)[..., None], _gather_rows(batch.edges, batch.reverse.clamp(min=0)), 0.0)
        pair = torch.cat(
            [batch.edges, backwards, _gather_rows(batch.nodes, batch.senders), _gather_rows(batch.nodes, batch.receivers)], -1
        )
        pooled = _masked_pool(torch.relu(_mlp(w, "f", pair)), batch.edge_mask.to(pair.dtype), self.readout)
        return _mlp(w, "g", pooled)[..., 0]


class DenseStack:
    """M relational models on one split's padded graphs: :meth:`logits` of batches given as indices.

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
        self.parameters = network.parameters
        self.scales = None
        if scales is not None:
            arrays = [scale.arrays() for scale in scales]
            self.scales = {
                name: torch.as_tensor(np.stack([a[name] for a in arrays]), dtype=torch.float64, device=graphs.labels.device)
                for name in arrays[0]
            }

    def logits(self, index: torch.Tensor) -> torch.Tensor:
        """(M, B) logits of the scenes ``index`` (M, B) (model m's batch in row m)."""
        return self.network(dense_batch(self.graphs, index, self.scales, node_edges=self.node_edges))
