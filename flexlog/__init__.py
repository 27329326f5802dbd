"""FlexLoG 6-DoF grasp detection: guidance, regions, the Local Grasp model, decoding, the GraspNet metric, an
analytic baseline and the Drake block.

    from flexlog.detector import FlexLoG          # detect(depth, intrinsics, guidance, X_WC) -> GraspSet
    from flexlog.system import FlexLoGSystem      # the same as a Drake LeafSystem

The core never imports `station` or `planning`; only `flexlog.system` imports pydrake.
"""
