"""relviz: the workspace's files in the Rerun viewer.

relsim pair datasets (:mod:`relviz.pairs`), relembed training runs (:mod:`relviz.training`) and relation
embeddings (:mod:`relviz.embeddings`); :mod:`relviz.detect` recognises a file by its contents and says
which kinds a later relviz adds. relviz reads files and never changes them.
"""

__version__ = "0.1.0"
