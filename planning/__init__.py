"""From grasps to motion: UR5e IK (`ik`), collision checking from the observed cloud (`collision`), OMPL planning
(`ompl_planner`), TOPPRA timing (`timing`) and the pick-and-place controller block (`pick`)."""
