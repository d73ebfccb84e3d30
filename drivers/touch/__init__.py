"""The 3D Systems Touch: its model (kinematics, dynamics, URDFs) and the OpenHaptics backend."""
