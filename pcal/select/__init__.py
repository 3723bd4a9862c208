"""Voxel-centric selection: scoring strategies, the label store, selection and annotation rounds."""
