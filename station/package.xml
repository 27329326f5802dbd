<?xml version="1.0"?>
<!-- Makes Drake resolve package://station/... to this folder (PackageMap.AddPackageXml, see station/ur5e.py). -->
<package format="2">
  <name>station</name>
  <version>0.5.0</version>
  <description>Models of the simulated grasping station: UR5e arm, Robotiq 2F-85 gripper, table and bin.</description>
  <maintainer email="maintainers@example.com">flexlog-station maintainers</maintainer>
  <license>BSD-3-Clause</license>
</package>
