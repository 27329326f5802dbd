"""Training-data pipeline of FlexLoG: per-object grasp annotation (`annotate`), later scene labels and regions."""
