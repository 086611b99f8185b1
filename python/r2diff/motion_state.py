"""The state of one motion waypoint, the dataset contract shared by every stage and the engine
(include/r2diff/motion_state.hpp): [u, v, z, r6d (6), g] — pixel position and camera depth of the hand,
its camera-frame rotation as the first two columns of the rotation matrix, and the grasp (1 = open)."""

STATE_DIM = 10
UV, Z, ROT, GRIP = slice(0, 2), 2, slice(3, 9), 9
