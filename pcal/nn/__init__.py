"""Sparse convolution in plain PyTorch (CPU and CUDA, no compiled extension) and the networks."""
