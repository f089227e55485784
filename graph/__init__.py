"""graph/: the MAP pose estimator on GTSAM iSAM2 (paper section 4.3, eq. 16-19).

- `keys`: the one place GTSAM keys are composed (>= 16 million agents);
- `noise`, `factors`: named noise and factor builders, one per term of eq. (16)-(18);
- `fleet_graph.FleetGraph`: the online iSAM2 estimator (keyframing, gating, merges, marginals);
- `gating`: chi-square and PCM-style consistency checks, range-based frame alignment;
- `batch`: Levenberg-Marquardt and GNC on the same factors; `g2o`: pose-graph file I/O;
- `scan_matching`: 2D point-to-plane ICP with a covariance from the fit;
- `types`: the plain dataclasses the rest of GPC sees. Never imports torch or HTTP code.
"""
