"""Video to measurements: frame sources, ArUco poses and psi, dark dots and lateral strains."""
