"""helixlab's science: pure functions on numpy arrays.

Kinematics of the helix-forming actuator (Eq. 7–17 of Mutlu, Alici & Li), the quintic
tip-trajectory model (Eq. 18–19), meshes and their file formats. Nothing here reads settings,
opens a database or touches a file it was not handed; ``api`` and ``services`` build on it.
"""
