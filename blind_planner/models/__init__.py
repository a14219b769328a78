"""Dynamics models: centred local affine models and Theta sets (``affine``), least-squares identification
of a tile's model (``identification``), and the true control-affine dynamics that only the simulator and
the evaluation tools may use (``true_dynamics``).

Imports ``geometry`` and ``errors``.
"""
