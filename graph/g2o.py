"""g2o pose-graph import and export on top of `gtsam.readG2o` / `gtsam.writeG2o`.

Files may be gzip-compressed (`.g2o.gz`, as in the data directory's `pose_graphs/`); GTSAM reads
only plain files, so those go through a temporary file.
"""

from __future__ import annotations

import gzip
import logging
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import gtsam
import numpy as np

from api.errors import InputError
from graph.batch import BatchProblem

_log = logging.getLogger(__name__)


@contextmanager
def _plain_file(source: str | os.PathLike[str] | IO[str]) -> Iterator[str]:
    if not isinstance(source, str | os.PathLike):
        with tempfile.NamedTemporaryFile("w", suffix=".g2o", delete=False) as tmp:
            tmp.write(source.read())
        try:
            yield tmp.name
        finally:
            os.unlink(tmp.name)
        return
    path = Path(source)
    if not path.is_file():
        raise InputError(f"g2o file {path} not found: check the data directory (GPC_DATA_DIR)")
    if path.suffix != ".gz":
        yield str(path)
        return
    with tempfile.NamedTemporaryFile("wb", suffix=".g2o", delete=False) as unzipped:
        unzipped.write(gzip.decompress(path.read_bytes()))
    try:
        yield unzipped.name
    finally:
        os.unlink(unzipped.name)


def is_3d_g2o(source: str | os.PathLike[str]) -> bool:
    """True when the file holds SE(3) vertices or edges."""
    path = Path(source)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        for line in f:
            if line.startswith(("VERTEX_SE3", "EDGE_SE3")):
                return True
            if line.startswith(("VERTEX_SE2", "EDGE_SE2")):
                return False
    return False


def load_g2o(
    source: str | os.PathLike[str] | IO[str],
    *,
    is_3d: bool = False,
    prior_sigma: float | None = 1e-6,
) -> BatchProblem:
    """Read a g2o graph; `prior_sigma` (None: none) pins the first pose to fix the gauge."""
    with _plain_file(source) as filename:
        graph, initial = gtsam.readG2o(filename, is_3d)
    if initial.size() == 0:
        raise InputError("g2o graph has no vertices: it needs VERTEX_SE2/VERTEX_SE3 lines")
    if prior_sigma is not None:
        first = min(initial.keys())
        if is_3d:
            model = gtsam.noiseModel.Isotropic.Sigma(6, prior_sigma)
            graph.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), model))
        else:
            model = gtsam.noiseModel.Isotropic.Sigma(3, prior_sigma)
            graph.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), model))
    _log.info("loaded g2o graph: %d factors, %d poses", graph.size(), initial.size())
    return BatchProblem(graph=graph, initial=initial, known_inliers=list(range(graph.size())))


def save_g2o(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, path: str | os.PathLike[str]
) -> None:
    """Write factors and values as g2o (priors are not part of the format and are dropped)."""
    gtsam.writeG2o(graph, values, str(path))


def poses_xyt(values: gtsam.Values) -> np.ndarray:
    """(N, 3) array of the Pose2 values, in key order."""
    return np.array(
        [[p.x(), p.y(), p.theta()] for p in (values.atPose2(k) for k in sorted(values.keys()))]
    )
