"""Grasp detectors without learning, the side-by-side references for FlexLoG's quality and speed figures.

    from flexlog.baselines import AntipodalDetector
    grasps_W = AntipodalDetector().detect(depth, intrinsics, X_WC=X_WC)
"""

from flexlog.baselines.antipodal import AntipodalConfig, AntipodalDetector

__all__ = ["AntipodalConfig", "AntipodalDetector"]
