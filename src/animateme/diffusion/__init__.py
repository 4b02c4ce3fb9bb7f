"""animateme.diffusion"""
