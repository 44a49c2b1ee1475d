"""Bridges to the robotics and navigation ecosystem.

- :mod:`app.bridges.ros`: recorded ``geometry_msgs/WrenchStamped`` topics from ROS 1 and ROS 2
  bags (rosbags) and ``rostopic echo -p`` CSV files, as arrays for the material fit and replay.
- :mod:`app.bridges.netft`: an ATI Net F/T sensor's RDT UDP stream forwarded to a plan's live
  websocket (console entry ``bonedrill-netft``), and an RDT emulator for tests and demos.
- :mod:`app.bridges.igtl`: the recognized state and the drill-tip transform published over
  OpenIGTLink (3D Slicer's OpenIGTLinkIF, PLUS) while runs are live; off by default.

The bridges' packages are the optional dependency group ``bridges``; each module imports its
package only when it is used.
"""
