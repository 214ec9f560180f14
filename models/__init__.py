"""The physics of slow kinks: the 0D viscoelastic truss, the 1D chain and front speeds.

Pure numpy/scipy, no I/O. Dimensionless throughout (DESIGN.md section 2).
"""
