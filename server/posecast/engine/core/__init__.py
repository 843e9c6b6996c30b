"""Maths and data every wing uses: rotations, kinematics, IK, skeleton, noise, emotion,
random streams, per-slot arrays, the BML interface types (blocks in, feedback events out)."""
