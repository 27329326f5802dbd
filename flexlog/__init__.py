"""FlexLoG 6-DoF grasp detection: guidance, regions, the Local Grasp model, decoding, the GraspNet metric, an
analytic baseline and the Drake block.

    from flexlog.detector import FlexLoG              # detect(depth, intrinsics, guidance, X_WC) -> Detection
    from flexlog.detection import GraspDetector       # the contract every detector implements
    from flexlog.system import GraspDetectorSystem    # any detector as a Drake LeafSystem

The detection core never imports `station` or `planning` (only `flexlog.data`, which renders training scenes,
does); of the core, `flexlog.system`, the config loader (`flexlog.config`) and training import pydrake.
"""
