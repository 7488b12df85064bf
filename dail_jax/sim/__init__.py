"""Simulation core: dual-UR5 scene, kinematics, Cartesian controller, batched env."""
