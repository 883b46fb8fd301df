"""relsim datasets: MCAP files of protobuf messages, one per scene, in a registered format.

Modules, each importing only those before it: :mod:`~relsim.datasets.format` (formats, errors, metadata
digest), :mod:`~relsim.datasets.scan` (the damage-tolerant layout scanner), :mod:`~relsim.datasets.writer`,
:mod:`~relsim.datasets.manifest` (shard files and manifests), :mod:`~relsim.datasets.reader` (one file),
:mod:`~relsim.datasets.shards` (sharded datasets and :func:`~relsim.datasets.shards.open_dataset`) and
:mod:`~relsim.datasets.check`. The layout and its integrity rules: docs/design/datasets.md.
"""
