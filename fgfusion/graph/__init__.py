"""GTSAM factor-graph attitude smoother: batch, iSAM2 and fixed-lag."""
