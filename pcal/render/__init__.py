"""Off-screen pyvista renderers: scans by class, error maps, selections, category frequencies.

VTK loads when this package is first used (not on ``import pcal``).
"""
