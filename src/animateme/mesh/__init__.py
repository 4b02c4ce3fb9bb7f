"""animateme.mesh"""
