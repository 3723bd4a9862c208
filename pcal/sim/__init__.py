"""A LiDAR simulator: procedural street scenes ray cast with Open3D, written in native formats.

``pcal.sim.simulate`` makes labelled scans for four domains (``synthetic``, ``kitti64``,
``nuscenes32``, ``poss40``) that differ in sensor, noise, intensity and object shapes.
"""
