"""frontend_model/: the GPC learned front-end (paper section 4.1-4.2, eq. 5-15).

- `config.py`: `ModelConfig`, the `model` section of the config tree (and its `train` settings);
- `scans.py`: scans as polar grids and their exact SE(2) re-projection (numpy);
- `model.py`: ring Perceiver encoder (eq. 5-7), gestalt similarity (eq. 8-13), Gumbel-softmax,
  place descriptor, and the NoPerceiver CNN;
- `calibrator.py`: eq. (14), the coarse-to-fine search over `Z_b o x`, and `Calibrator`;
- `consensus.py`: eq. (15) over all agents;
- `train.py`: the training loop on caller-given `PairBatch`es, checkpoints, `load_default_model`;
- `scan_context.py`: the Scan Context baseline (Kim & Kim 2018), numpy;
- `weights/gpc.pt`: the shipped weights (`gpc train`, docs/frontend.md);
- `types.py`: the plain results `gpc_server` reads (`RelativePose`, `ConsensusResult`).

Inference on a pair of 2D scans:

    from frontend_model.calibrator import Calibrator
    from frontend_model.train import load_default_model
    rel = Calibrator(model=load_default_model()).calibrate(ranges_a, ranges_b, Lidar2DParams())
    rel.T_a_b, rel.cov_xyt, rel.confidence

This package never imports gtsam, `graph/` or `gpc_server/`.
"""
