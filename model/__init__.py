"""The model layer: the conditioned Wan2.1-VACE model, its frozen parts, the CLUB estimator, the FLOP model, build and
parallelize."""
