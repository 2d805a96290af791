"""cosim: one pilot supervising a team of fixed-wing UAVs.

A co-simulation of JSBSim 6-DOF aircraft in a leader-follower formation, with the receding-horizon
switching-time optimiser of Ding, Powers, Egerstedt and Young, "An Optimal Timing Approach to
Controlling Multiple UAVs", advising the pilot which UAV should lead and when.

Importing this package is cheap: submodules are imported on use, nothing is compiled, opened or
created at import time.
"""

__version__ = "0.1.0"
