"""CANopen drive layer (CiA 301 + CiA 402) on python-can, and the simulated drive.

network.DriveNetwork is the master the control loop uses; sim_drive.SimulatedBus is the
simulator behind it. The modules are named after the standard's services and objects.
"""

from controller.canopen.network import DriveError, DriveEvent, DriveNetwork, JointFeedback

__all__ = ["DriveError", "DriveEvent", "DriveNetwork", "JointFeedback"]
