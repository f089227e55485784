"""graph/: the MAP pose estimator on GTSAM iSAM2 (paper section 4.3, eq. 16-19)."""
