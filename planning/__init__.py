"""From grasps to motion: UR5e IK, collision checking, OMPL planning, TOPPRA timing, pick-and-place control.

Not built yet; see the project's issues.
"""
