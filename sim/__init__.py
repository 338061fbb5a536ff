"""Functional core of the diver-AUV cooperation system.

Implements the guidance, navigation and control stack of "Cooperation between Humans and
Robots Underwater" (shared/paper/paper.md): diver tracking (eq. 1-8), the 6-DOF vehicle
(eq. 9-10), the moving path-following outer loop (eq. 11-20), the SO(3) attitude
controller (eq. 21-27), the inner loop (eq. 28-33) and the ocean-current observer (V-D).

This package never imports the console or viser.
"""
